/*
 * stvision_feedback.h -- the stvision live feedback datagram, protocol version 1.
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
 *   68  4 uint32   reserved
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

#define STVF_TS_VALID 1u     /* values may be used */
#define STVF_TS_MEASURED 2u  /* measured in this frame (else coasting on the model) */
#define STVF_TS_REFERENCE 4u /* the fixed reference target */

/* return codes of stvf_parse (negative: ignore the datagram) */
#define STVF_ERR_FOREIGN -1  /* not an stvision datagram (magic) */
#define STVF_ERR_VERSION -2  /* unsupported version */
#define STVF_ERR_LENGTH -3   /* truncated or inconsistent sizes */
#define STVF_ERR_CRC -4      /* corrupted */
#define STVF_ERR_ENDIAN -5   /* this host is not little-endian (byte-swap needed) */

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
    uint32_t reserved;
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

#ifdef __cplusplus
}
#endif
#endif /* STVISION_FEEDBACK_H */
