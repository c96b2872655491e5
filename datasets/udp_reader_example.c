/*
 * udp_reader_example.c -- read the stvision feedback stream in plain C (POSIX sockets).
 *
 *   gcc -O2 -std=c11 -I stvision datasets/udp_reader_example.c -o udp_reader
 *   ./udp_reader 127.0.0.1 9870 [COUNT] [--from IP[:PORT]] [--key-file KEY]
 *                                           # bind HOST:PORT, print COUNT datagrams (0 = forever)
 *   ./udp_reader --file a.bin [b.bin ...]   # decode datagrams saved to files
 *
 * Start `stvision live ... --publish udp://127.0.0.1:9870` (same host) or
 * `--publish udp://<this host's IP>:9870` and bind that address here.
 * Output, one line per datagram then one per target:
 *   D seq frame flags t_capture_ns t_publish_ns t_wall_ns t_s n_targets latency_ms
 *   T index name_hash status age_ms x_mm y_mm vx_mm_s vy_mm_s ax_mm_s2 ay_mm_s2 std[0..5]
 * (latency_ms = receive CLOCK_MONOTONIC - t_capture_ns: meaningful on the same host only.)
 * Malformed or foreign datagrams print "E code" and are otherwise ignored. Accepted only:
 * datagrams from --from (default: the first sender, pinned), with a CRC, of the current
 * session with increasing seq (stvf_stream_accept); with --key-file, with a valid
 * HMAC-SHA256 tag. Others print "R code sender" (rejected). Stops at the session's end.
 */
#define _POSIX_C_SOURCE 200809L
#include <arpa/inet.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "stvision_feedback.h"

#define MAXT 64

static void print_datagram(const uint8_t *buf, size_t n, double latency_ms)
{
    stvf_header h;
    stvf_target t[MAXT];
    int nt = stvf_parse(buf, n, &h, t, MAXT);
    if (nt < 0) {
        printf("E %d\n", nt);
        return;
    }
    printf("D %llu %lld %u %llu %llu %lld %.17g %d %.6f\n", (unsigned long long)h.seq,
           (long long)h.frame, h.flags, (unsigned long long)h.t_capture_ns,
           (unsigned long long)h.t_publish_ns, (long long)h.t_wall_ns, h.t_s, nt, latency_ms);
    for (int i = 0; i < nt && i < MAXT; ++i) {
        const stvf_target *r = &t[i];
        printf("T %u %u %u %.9g %.17g %.17g %.17g %.17g %.17g %.17g", r->index, r->name_hash,
               r->status, (double)r->age_ms, r->x_mm, r->y_mm, r->vx_mm_s, r->vy_mm_s,
               r->ax_mm_s2, r->ay_mm_s2);
        for (int k = 0; k < 6; ++k) printf(" %.17g", r->std[k]);
        printf("\n");
    }
}

static int load_key(const char *path, uint8_t *key, size_t cap, size_t *n)
{
    FILE *f = fopen(path, "rb");
    if (!f) return -1;
    *n = fread(key, 1, cap, f);
    fclose(f);
    while (*n > 0 && (key[*n - 1] == '\n' || key[*n - 1] == '\r' || key[*n - 1] == ' ')) --*n;
    return *n >= 16 ? 0 : -1;
}

int main(int argc, char **argv)
{
    static uint8_t buf[STVF_MAX_DATAGRAM + 16];
    if (argc >= 2 && strcmp(argv[1], "--file") == 0) {
        for (int a = 2; a < argc; ++a) {
            FILE *f = fopen(argv[a], "rb");
            if (!f) { perror(argv[a]); return 1; }
            size_t n = fread(buf, 1, sizeof buf, f);
            fclose(f);
            print_datagram(buf, n, 0.0);
        }
        return 0;
    }
    if (argc < 3) {
        fprintf(stderr, "usage: %s HOST PORT [COUNT] [--from IP[:PORT]] [--key-file KEY] | "
                        "--file FILE...\n", argv[0]);
        return 2;
    }
    long count = (argc > 3 && argv[3][0] != '-') ? atol(argv[3]) : 0;
    struct in_addr from_ip = {0};
    int have_from = 0, from_port = 0;
    uint8_t key[256];
    size_t key_len = 0;
    for (int a = 3; a < argc; ++a) {
        if (strcmp(argv[a], "--from") == 0 && a + 1 < argc) {
            char host[64];
            snprintf(host, sizeof host, "%s", argv[++a]);
            char *colon = strchr(host, ':');
            if (colon) { *colon = 0; from_port = atoi(colon + 1); }
            if (inet_pton(AF_INET, host, &from_ip) != 1) { fprintf(stderr, "bad --from\n"); return 2; }
            have_from = 1;
        } else if (strcmp(argv[a], "--key-file") == 0 && a + 1 < argc) {
            if (load_key(argv[++a], key, sizeof key, &key_len)) {
                fprintf(stderr, "cannot read a key of 16 bytes or more from %s\n", argv[a]);
                return 2;
            }
        }
    }
    int s = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in a = {0};
    a.sin_family = AF_INET;
    a.sin_port = htons((uint16_t)atoi(argv[2]));
    if (inet_pton(AF_INET, argv[1], &a.sin_addr) != 1 || bind(s, (struct sockaddr *)&a, sizeof a)) {
        perror("bind");
        return 1;
    }
    printf("READY\n");
    fflush(stdout);
    stvf_stream stream;
    stvf_stream_init(&stream, 1.0);
    for (long i = 0; count == 0 || i < count;) {
        struct sockaddr_in src;
        socklen_t sl = sizeof src;
        ssize_t n = recvfrom(s, buf, sizeof buf, 0, (struct sockaddr *)&src, &sl);
        if (n < 0) { perror("recvfrom"); break; }
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        uint64_t now = (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
        stvf_header h;
        stvf_target t[1];
        int rc = stvf_parse(buf, (size_t)n, &h, t, 0);
        if (rc >= 0 && h.crc32 == 0) rc = STVF_ERR_NO_CRC;
        if (rc >= 0 && key_len) rc = stvf_verify_hmac(buf, (size_t)n, key, key_len);
        if (rc >= 0) {
            if (!have_from) { /* pin the first sender of a well-formed datagram */
                from_ip = src.sin_addr; from_port = ntohs(src.sin_port); have_from = 1;
            }
            if (src.sin_addr.s_addr != from_ip.s_addr ||
                (from_port && ntohs(src.sin_port) != from_port)) {
                printf("R sender %s:%d\n", inet_ntoa(src.sin_addr), ntohs(src.sin_port));
                continue;
            }
            rc = stvf_stream_accept(&stream, &h, (double)now * 1e-9);
        }
        if (rc < 0) {
            printf("R %d\n", rc);
            fflush(stdout);
            continue;
        }
        uint64_t cap;
        memcpy(&cap, buf + 32, 8); /* t_capture_ns */
        print_datagram(buf, (size_t)n, (double)(int64_t)(now - cap) * 1e-6);
        fflush(stdout);
        ++i;
        if (h.flags & STVF_FLAG_END_OF_STREAM) break;
    }
    close(s);
    return 0;
}
