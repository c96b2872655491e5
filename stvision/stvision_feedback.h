/*
 * stvision_feedback.h -- the stvision live feedback datagram, protocol version 1 (revision 2).
 *
 * One UDP datagram per published camera frame: a 72-byte header followed by
 * target_count records of 112 bytes. Everything is little-endian; floats are IEEE-754.
 * The same layout is defined in Python in stvision/protocol.py (the reference).
 *
 * Header (offset, size, type, field):
 *    0  4 char[4]  magic         "STVF"
 *    4  2 uint16   version       1
 *    6  2 uint16   header_size   72 (targets start here)
 *    8  2 uint16   target_count  N
 *   10  2 uint16   target_size   112
 *   12  4 uint32   flags         STVF_FLAG_*
 *   16  8 uint64   seq           sequence number, +1 per datagram (gaps = lost datagrams)
 *   24  8 int64    frame         camera frame index (-1: none)
 *   32  8 uint64   t_capture_ns  CLOCK_MONOTONIC ns, frame available (publisher's host)
 *   40  8 uint64   t_publish_ns  CLOCK_MONOTONIC ns, datagram sent (publisher's host)
 *   48  8 int64    t_wall_ns     CLOCK_REALTIME ns since the Unix epoch, datagram sent
 *   56  8 float64  t_s           time the states refer to, s (source clock)
 *   64  4 uint32   crc32         zlib CRC-32 of the datagram with this field zeroed (0: none)
 *   68  4 uint32   session       random id of the publisher run (0: an older publisher)
 * With STVF_FLAG_AUTHENTICATED, header_size is 96 and an authentication extension follows:
 *   72  4 char[4]  auth_magic    "HMAC"
 *   76  4 uint32   key_id        chosen by the user (not secret)
 *   80 16 uint8    tag           HMAC-SHA256(key, datagram with crc32 and tag zeroed)[0..15]
 * (a reader that ignores the extension still finds the targets at header_size).
 * Target i at offset 72 + 112*i:
 *    0  4 uint32   index         position in the targets file
 *    4  4 uint32   name_hash     FNV-1a 32 of the target's UTF-8 name
 *    8  2 uint16   status        STVF_TS_* (only use values when STVF_TS_VALID is set)
 *   10  2 uint16   reserved
 *   12  4 float32  age_ms        ms since last measured (coasting time)
 *   16  8 float64  x_mm, 24 y_mm, 32 vx_mm_s, 40 vy_mm_s, 48 ax_mm_s2, 56 ay_mm_s2
 *   64 48 float64  std[6]        standard deviations of x, y, vx, vy, ax, ay
 *
 * The packed structs below have exactly these offsets (checked by static asserts), so on a
 * little-endian machine a received buffer can be memcpy'd into them. stvf_parse() does
 * that with all the checks a controller should make.
 *
 * Minimal C reader (see datasets/udp_reader_example.c for a complete program):
 *
 *   #include "stvision_feedback.h"
 *   uint8_t buf[STVF_MAX_DATAGRAM];
 *   stvf_header h; stvf_target t[16];
 *   ssize_t n = recv(sock, buf, sizeof buf, 0);
 *   int nt = stvf_parse(buf, (size_t)n, &h, t, 16);   // < 0: ignore the datagram
 *   if (nt >= 0 && (t[1].status & STVF_TS_VALID)) use(t[1].x_mm, t[1].ax_mm_s2);
 *
 * Receiving safely (see docs/live.md, "Security of the feedback stream"):
 *   - accept datagrams only from the publisher's address (compare recvfrom's address);
 *   - stvf_stream_accept(): one session at a time, increasing seq, end-of-stream only
 *     within the session (a stray or forged one cannot stop the reader);
 *   - require a CRC (h.crc32 != 0) and, on untrusted networks, a shared key:
 *     stvf_verify_hmac() (HMAC-SHA256, RFC 2104 / FIPS 180-4, written from the specs);
 *   - stvf_plausible(): reject non-finite or out-of-range values before a controller
 *     sees them.
 *
 * BSD-3-Clause, stvision developers.
 */
#ifndef STVISION_FEEDBACK_H
#define STVISION_FEEDBACK_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#ifdef __cplusplus
extern "C" {
#endif

#define STVF_MAGIC "STVF"
#define STVF_VERSION 1u
#define STVF_HEADER_SIZE 72u
#define STVF_TARGET_SIZE 112u
#define STVF_MAX_TARGETS 512u
#define STVF_MAX_DATAGRAM (STVF_HEADER_SIZE + STVF_MAX_TARGETS * STVF_TARGET_SIZE)
#define STVF_DEFAULT_PORT 9870

#define STVF_FLAG_END_OF_STREAM 1u /* source ended / publisher stopping: no valid target */
#define STVF_FLAG_SOURCE_ERROR 2u  /* ... because of an error (camera disconnected) */
#define STVF_FLAG_PREDICTED 4u     /* states predicted ahead to t_s */
#define STVF_FLAG_AUTHENTICATED 8u /* the HMAC extension follows the 72-byte header */
#define STVF_AUTH_HEADER_SIZE 96u
#define STVF_TAG_SIZE 16u

#define STVF_TS_VALID 1u     /* values may be used */
#define STVF_TS_MEASURED 2u  /* measured in this frame (else coasting on the model) */
#define STVF_TS_REFERENCE 4u /* the fixed reference target */

/* return codes of stvf_parse (negative: ignore the datagram) */
#define STVF_ERR_FOREIGN -1  /* not an stvision datagram (magic) */
#define STVF_ERR_VERSION -2  /* unsupported version */
#define STVF_ERR_LENGTH -3   /* truncated or inconsistent sizes */
#define STVF_ERR_CRC -4      /* corrupted */
#define STVF_ERR_ENDIAN -5   /* this host is not little-endian (byte-swap needed) */
#define STVF_ERR_NO_CRC -6   /* no CRC where one is required */
#define STVF_ERR_AUTH -7     /* missing or wrong HMAC tag */
#define STVF_ERR_STALE -8    /* seq not above the last of the session (replay, duplicate, late) */
#define STVF_ERR_SESSION -9  /* another session while the current one is live, or an old one */

#pragma pack(push, 1)
typedef struct {
    char magic[4];
    uint16_t version;
    uint16_t header_size;
    uint16_t target_count;
    uint16_t target_size;
    uint32_t flags;
    uint64_t seq;
    int64_t frame;
    uint64_t t_capture_ns;
    uint64_t t_publish_ns;
    int64_t t_wall_ns;
    double t_s;
    uint32_t crc32;
    uint32_t session; /* "reserved" in the first revision */
} stvf_header;

typedef struct {
    uint32_t index;
    uint32_t name_hash;
    uint16_t status;
    uint16_t reserved;
    float age_ms;
    double x_mm;
    double y_mm;
    double vx_mm_s;
    double vy_mm_s;
    double ax_mm_s2;
    double ay_mm_s2;
    double std[6]; /* x_mm, y_mm, vx_mm_s, vy_mm_s, ax_mm_s2, ay_mm_s2 */
} stvf_target;
#pragma pack(pop)

#if defined(__cplusplus)
#define STVF_STATIC_ASSERT(c, m) static_assert(c, m)
#else
#define STVF_STATIC_ASSERT(c, m) _Static_assert(c, m)
#endif
STVF_STATIC_ASSERT(sizeof(stvf_header) == STVF_HEADER_SIZE, "header is 72 bytes");
STVF_STATIC_ASSERT(sizeof(stvf_target) == STVF_TARGET_SIZE, "target is 112 bytes");
STVF_STATIC_ASSERT(offsetof(stvf_header, seq) == 16, "seq at 16");
STVF_STATIC_ASSERT(offsetof(stvf_header, frame) == 24, "frame at 24");
STVF_STATIC_ASSERT(offsetof(stvf_header, t_capture_ns) == 32, "t_capture_ns at 32");
STVF_STATIC_ASSERT(offsetof(stvf_header, t_publish_ns) == 40, "t_publish_ns at 40");
STVF_STATIC_ASSERT(offsetof(stvf_header, t_wall_ns) == 48, "t_wall_ns at 48");
STVF_STATIC_ASSERT(offsetof(stvf_header, t_s) == 56, "t_s at 56");
STVF_STATIC_ASSERT(offsetof(stvf_header, crc32) == 64, "crc32 at 64");
STVF_STATIC_ASSERT(offsetof(stvf_target, age_ms) == 12, "age_ms at 12");
STVF_STATIC_ASSERT(offsetof(stvf_target, x_mm) == 16, "x_mm at 16");
STVF_STATIC_ASSERT(offsetof(stvf_target, ay_mm_s2) == 56, "ay_mm_s2 at 56");
STVF_STATIC_ASSERT(offsetof(stvf_target, std) == 64, "std at 64");
STVF_STATIC_ASSERT(sizeof(double) == 8 && sizeof(float) == 4, "IEEE-754 sizes");

/* zlib / IEEE 802.3 CRC-32 (bitwise; ~1 us for a 520-byte datagram). */
static inline uint32_t stvf_crc32(const uint8_t *p, size_t n, size_t skip_at)
{
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; ++i) {
        /* the 4 CRC bytes at skip_at count as zero */
        uint8_t b = (i >= skip_at && i < skip_at + 4) ? 0 : p[i];
        c ^= b;
        for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
    }
    return c ^ 0xFFFFFFFFu;
}

/* FNV-1a 32-bit hash of a NUL-terminated target name (compare with name_hash). */
static inline uint32_t stvf_name_hash(const char *name)
{
    uint32_t h = 0x811C9DC5u;
    for (const unsigned char *s = (const unsigned char *)name; *s; ++s) h = (h ^ *s) * 0x01000193u;
    return h;
}

/*
 * Check and decode a received datagram. Fills *h and up to max_targets records of t.
 * Returns the datagram's target count (>= 0, may exceed max_targets: only the first
 * max_targets are filled) or a negative STVF_ERR_* code: ignore the datagram.
 */
static inline int stvf_parse(const uint8_t *buf, size_t len, stvf_header *h, stvf_target *t,
                             int max_targets)
{
    const uint16_t one = 1;
    if (*(const uint8_t *)&one != 1) return STVF_ERR_ENDIAN;
    if (len < 4 || memcmp(buf, STVF_MAGIC, 4) != 0) return STVF_ERR_FOREIGN;
    if (len < STVF_HEADER_SIZE) return STVF_ERR_LENGTH;
    memcpy(h, buf, sizeof *h);
    if (h->version != STVF_VERSION) return STVF_ERR_VERSION;
    if (h->header_size < STVF_HEADER_SIZE || h->target_size < STVF_TARGET_SIZE ||
        h->target_count > STVF_MAX_TARGETS ||
        len != (size_t)h->header_size + (size_t)h->target_count * h->target_size)
        return STVF_ERR_LENGTH;
    if (h->crc32 != 0 && stvf_crc32(buf, len, 64) != h->crc32) return STVF_ERR_CRC;
    int n = h->target_count;
    for (int i = 0; i < n && i < max_targets; ++i)
        memcpy(&t[i], buf + h->header_size + (size_t)i * h->target_size, sizeof t[i]);
    return n;
}

/* ---- SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104), for the authenticated mode ---- */

typedef struct {
    uint32_t h[8];
    uint64_t len;   /* bytes hashed */
    uint8_t buf[64];
    size_t n;       /* bytes in buf */
} stvf_sha256;

#define STVF_ROR(x, r) (((x) >> (r)) | ((x) << (32 - (r))))

static inline void stvf_sha256_block(stvf_sha256 *c, const uint8_t *p)
{
    static const uint32_t k[64] = {
        0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u,
        0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu,
        0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu,
        0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau, 0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u,
        0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu,
        0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
        0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u, 0x19a4c116u,
        0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
        0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u,
        0xc67178f2u};
    uint32_t w[64], a, b, cc, d, e, f, g, h;
    for (int i = 0; i < 16; ++i)
        w[i] = (uint32_t)p[4 * i] << 24 | (uint32_t)p[4 * i + 1] << 16 |
               (uint32_t)p[4 * i + 2] << 8 | (uint32_t)p[4 * i + 3];
    for (int i = 16; i < 64; ++i) {
        uint32_t s0 = STVF_ROR(w[i - 15], 7) ^ STVF_ROR(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = STVF_ROR(w[i - 2], 17) ^ STVF_ROR(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    a = c->h[0]; b = c->h[1]; cc = c->h[2]; d = c->h[3];
    e = c->h[4]; f = c->h[5]; g = c->h[6]; h = c->h[7];
    for (int i = 0; i < 64; ++i) {
        uint32_t S1 = STVF_ROR(e, 6) ^ STVF_ROR(e, 11) ^ STVF_ROR(e, 25);
        uint32_t t1 = h + S1 + ((e & f) ^ (~e & g)) + k[i] + w[i];
        uint32_t S0 = STVF_ROR(a, 2) ^ STVF_ROR(a, 13) ^ STVF_ROR(a, 22);
        uint32_t t2 = S0 + ((a & b) ^ (a & cc) ^ (b & cc));
        h = g; g = f; f = e; e = d + t1; d = cc; cc = b; b = a; a = t1 + t2;
    }
    c->h[0] += a; c->h[1] += b; c->h[2] += cc; c->h[3] += d;
    c->h[4] += e; c->h[5] += f; c->h[6] += g; c->h[7] += h;
}

static inline void stvf_sha256_init(stvf_sha256 *c)
{
    static const uint32_t h0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(c->h, h0, sizeof h0);
    c->len = 0;
    c->n = 0;
}

static inline void stvf_sha256_update(stvf_sha256 *c, const uint8_t *p, size_t n)
{
    c->len += n;
    while (n > 0) {
        size_t k = 64 - c->n < n ? 64 - c->n : n;
        memcpy(c->buf + c->n, p, k);
        c->n += k; p += k; n -= k;
        if (c->n == 64) { stvf_sha256_block(c, c->buf); c->n = 0; }
    }
}

static inline void stvf_sha256_final(stvf_sha256 *c, uint8_t out[32])
{
    uint64_t bits = c->len * 8u;
    uint8_t pad = 0x80, zero = 0, lenb[8];
    stvf_sha256_update(c, &pad, 1);
    while (c->n != 56) stvf_sha256_update(c, &zero, 1);
    for (int i = 0; i < 8; ++i) lenb[i] = (uint8_t)(bits >> (56 - 8 * i));
    stvf_sha256_update(c, lenb, 8);
    for (int i = 0; i < 8; ++i) {
        out[4 * i] = (uint8_t)(c->h[i] >> 24); out[4 * i + 1] = (uint8_t)(c->h[i] >> 16);
        out[4 * i + 2] = (uint8_t)(c->h[i] >> 8); out[4 * i + 3] = (uint8_t)c->h[i];
    }
}

/* HMAC-SHA256 (RFC 2104) of msg, where the bytes [skip_at, skip_at + skip_n) count as 0. */
static inline void stvf_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *msg,
                                    size_t n, size_t skip_at, size_t skip_n, uint8_t out[32])
{
    uint8_t k0[64] = {0}, pad[64], inner[32];
    stvf_sha256 c;
    if (key_len > 64) {
        stvf_sha256_init(&c); stvf_sha256_update(&c, key, key_len); stvf_sha256_final(&c, k0);
    } else {
        memcpy(k0, key, key_len);
    }
    for (int i = 0; i < 64; ++i) pad[i] = k0[i] ^ 0x36u;
    stvf_sha256_init(&c);
    stvf_sha256_update(&c, pad, 64);
    for (size_t i = 0; i < n; ++i) {
        uint8_t b = (i >= skip_at && i < skip_at + skip_n) ? 0 : msg[i];
        stvf_sha256_update(&c, &b, 1);
    }
    stvf_sha256_final(&c, inner);
    for (int i = 0; i < 64; ++i) pad[i] = k0[i] ^ 0x5cu;
    stvf_sha256_init(&c);
    stvf_sha256_update(&c, pad, 64);
    stvf_sha256_update(&c, inner, 32);
    stvf_sha256_final(&c, out);
}

/* The 16-byte tag of a datagram: HMAC-SHA256 with the crc32 (64..67) and tag (80..95)
 * fields taken as 0. The caller zeroes nothing: the skipped ranges are handled here. */
static inline void stvf_auth_tag(const uint8_t *key, size_t key_len, const uint8_t *buf,
                                 size_t len, uint8_t tag[STVF_TAG_SIZE])
{
    uint8_t tmp[STVF_MAX_DATAGRAM], full[32];
    if (len > sizeof tmp) len = sizeof tmp;
    memcpy(tmp, buf, len);
    memset(tmp + 64, 0, 4);
    if (len >= STVF_AUTH_HEADER_SIZE) memset(tmp + 80, 0, STVF_TAG_SIZE);
    stvf_hmac_sha256(key, key_len, tmp, len, 0, 0, full);
    memcpy(tag, full, STVF_TAG_SIZE);
}

/* 0 when the datagram carries a valid tag for key (constant-time compare), else
 * STVF_ERR_AUTH. Call after stvf_parse() accepted it. */
static inline int stvf_verify_hmac(const uint8_t *buf, size_t len, const uint8_t *key,
                                   size_t key_len)
{
    stvf_header h;
    uint8_t tag[STVF_TAG_SIZE], diff = 0;
    if (len < STVF_AUTH_HEADER_SIZE) return STVF_ERR_AUTH;
    memcpy(&h, buf, sizeof h);
    if (!(h.flags & STVF_FLAG_AUTHENTICATED) || h.header_size < STVF_AUTH_HEADER_SIZE ||
        memcmp(buf + 72, "HMAC", 4) != 0)
        return STVF_ERR_AUTH;
    stvf_auth_tag(key, key_len, buf, len, tag);
    for (unsigned i = 0; i < STVF_TAG_SIZE; ++i) diff |= (uint8_t)(tag[i] ^ buf[80 + i]);
    return diff == 0 ? 0 : STVF_ERR_AUTH;
}

/* ---- One session at a time, increasing sequence numbers ---- */

typedef struct {
    int have;               /* a session is current */
    int ended;              /* its end of stream was accepted */
    uint32_t session;
    uint64_t last_seq;
    double t_last_s;        /* receive time of the last accepted datagram */
    double timeout_s;       /* silence after which a new session may take over (e.g. 1.0) */
    uint32_t seen[64];      /* sessions seen (never accepted again), ring */
    unsigned n_seen;
} stvf_stream;

static inline void stvf_stream_init(stvf_stream *st, double timeout_s)
{
    memset(st, 0, sizeof *st);
    st->timeout_s = timeout_s;
}

/* 0: accept h (received at now_s; same clock every call); STVF_ERR_STALE or
 * STVF_ERR_SESSION: ignore it. Check the sender's address before calling. */
static inline int stvf_stream_accept(stvf_stream *st, const stvf_header *h, double now_s)
{
    int silent = !st->have || now_s - st->t_last_s > st->timeout_s;
    int same = st->have && h->session == st->session;
    int legacy_restart = same && h->session == 0 && (st->ended || silent) && h->seq <= st->last_seq;
    if (!same || legacy_restart) {
        if (st->have && !st->ended && !silent) return STVF_ERR_SESSION;
        if (h->session != 0) {
            unsigned n = st->n_seen < 64 ? st->n_seen : 64;
            for (unsigned i = 0; i < n; ++i)
                if (st->seen[i] == h->session) return STVF_ERR_SESSION;
            st->seen[st->n_seen++ % 64] = h->session;
        }
        st->have = 1;
        st->ended = 0;
        st->session = h->session;
    } else if (h->seq <= st->last_seq) {
        return STVF_ERR_STALE;
    } else if (st->ended && !(h->flags & STVF_FLAG_END_OF_STREAM)) {
        return STVF_ERR_STALE;
    }
    st->last_seq = h->seq;
    st->t_last_s = now_s;
    if (h->flags & STVF_FLAG_END_OF_STREAM) st->ended = 1;
    return 0;
}

/* 1 when a valid target's values are finite and within the limits (|x|,|y| <= max_x_mm,
 * |vx|,|vy| <= max_v_mm_s, |ax|,|ay| <= max_a_mm_s2); else 0: treat the target as invalid. */
static inline int stvf_plausible(const stvf_target *t, double max_x_mm, double max_v_mm_s,
                                 double max_a_mm_s2)
{
    const double v[6] = {t->x_mm, t->y_mm, t->vx_mm_s, t->vy_mm_s, t->ax_mm_s2, t->ay_mm_s2};
    const double lim[6] = {max_x_mm, max_x_mm, max_v_mm_s, max_v_mm_s, max_a_mm_s2, max_a_mm_s2};
    for (int i = 0; i < 6; ++i)
        if (!(v[i] <= lim[i] && v[i] >= -lim[i])) return 0; /* NaN fails both */
    return 1;
}

#ifdef __cplusplus
}
#endif
#endif /* STVISION_FEEDBACK_H */
