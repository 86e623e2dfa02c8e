/* Host-side harness of the C core for tests/serial/test_firmware.py (not firmware):
 *   board_host decode   bytes on stdin -> one line per frame: "FRAME type seq flags v1 v2 ... [tail hex]",
 *                       "MSGERR code type seq" or "ERR reason"; then "STATS frames resyncs"
 *   board_host encode   lines "type seq flags v1 v2 ... [tail hex]" on stdin -> the frame's hex per line
 *   board_host board    a minimal follower board on stdin/stdout (a pty): Ping, ConfigGet, DriveConfig,
 *                       FollowerSetpoint (the "plant" jumps to the target), a FollowerState every 1 ms. */
#define _POSIX_C_SOURCE 200809L
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "../core/telecath_serial.h"
#include "../follower/follower_hw.h"

static const char *FRAME_ERRORS[TC_FRAME_ERRORS] = {"cobs", "short", "crc", "version", "oversize"};

static void print_message(const tc_frame *f, const tc_message *m) {
    const char *layout = tc_layout(f->type);
    printf("FRAME %u %u %u", f->type, f->seq, f->flags);
    for (size_t i = 0; i < m->n_values; i++) {
        if (layout[i] == 'f') printf(" %.9g", (double)m->values[i].f);
        else printf(" %lld", (long long)m->values[i].i);
    }
    if (strchr(layout, '*') != NULL) {
        printf(" ");
        for (size_t i = 0; i < m->tail_len; i++) printf("%02x", m->tail[i]);
        if (m->tail_len == 0) printf("-");
    }
    printf("\n");
}

static int decode_mode(void) {
    tc_decoder d;
    tc_frame f;
    tc_message m;
    int c;
    tc_decoder_init(&d);
    while ((c = getchar()) != EOF) {
        int r = tc_decoder_feed(&d, (uint8_t)c, &f);
        if (r < 0) {
            printf("ERR %s\n", FRAME_ERRORS[-1 - r]);
        } else if (r == 1) {
            int err = tc_unpack(f.type, f.payload, f.payload_len, &m);
            if (err) printf("MSGERR %d %u %u\n", err, f.type, f.seq);
            else print_message(&f, &m);
        }
    }
    printf("STATS %u %u\n", (unsigned)d.frames, (unsigned)d.resyncs);
    return 0;
}

static int encode_mode(void) {
    char line[2048];
    while (fgets(line, sizeof line, stdin)) {
        unsigned type, seq, flags;
        int used = 0;
        if (sscanf(line, "%u %u %u%n", &type, &seq, &flags, &used) != 3) continue;
        const char *layout = tc_layout((uint8_t)type);
        if (layout == NULL) {
            printf("UNKNOWN\n");
            continue;
        }
        tc_message m;
        m.n_values = 0;
        m.tail_len = 0;
        char *p = line + used;
        for (const char *c = layout; *c && *c != '*'; c++) {
            char *end;
            if (*c == 'f') m.values[m.n_values++].f = strtof(p, &end);
            else m.values[m.n_values++].i = strtoll(p, &end, 10);
            p = end;
        }
        if (strchr(layout, '*') != NULL) {
            while (*p == ' ') p++;
            while (p[0] && p[0] != '-' && p[1] && p[0] != '\n') {
                unsigned byte;
                sscanf(p, "%2x", &byte);
                m.tail[m.tail_len++] = (uint8_t)byte;
                p += 2;
            }
        }
        uint8_t payload[TC_MAX_PAYLOAD], out[TC_MAX_ENCODED + 1];
        size_t n = tc_pack((uint8_t)type, &m, payload);
        size_t len = tc_encode_frame((uint8_t)type, (uint16_t)seq, (uint8_t)flags, payload, n, out);
        for (size_t i = 0; i < len; i++) printf("%02x", out[i]);
        printf("\n");
    }
    return 0;
}

/* ------------------------------------------------------------------------------- a minimal board */
typedef struct {
    tc_endpoint ep;
    float position[FOLLOWER_DRIVES];
    uint16_t applied_seq;
    uint8_t grippers;
} board;

static void write_all(void *ctx, const uint8_t *bytes, size_t n) {
    (void)ctx;
    while (n) {
        ssize_t k = write(STDOUT_FILENO, bytes, n);
        if (k <= 0) return;
        bytes += k;
        n -= (size_t)k;
    }
}

static void drive_config(board *b, uint16_t request_seq, int i) {
    tc_message r;
    r.tail_len = 0;
    r.n_values = 8;
    r.values[0].i = request_seq;
    r.values[1].i = i;
    r.values[2].f = 1.0f / (4.0f * FOLLOWER_TAU_S[i]);
    r.values[3].f = 0.0f;
    r.values[4].f = 0.0f;
    r.values[5].f = FOLLOWER_SAFE_SPEED[i];
    r.values[6].f = FOLLOWER_MAX_ACCEL[i];
    r.values[7].f = FOLLOWER_COUNT_SIZE[i];
    tc_endpoint_send(&b->ep, TC_DRIVE_CONFIG, TC_FLAG_RESPONSE, &r);
}

static int on_message(void *ctx, const tc_frame *f, const tc_message *m, uint8_t *detail) {
    board *b = ctx;
    tc_message r;
    r.tail_len = 0;
    switch (f->type) {
    case TC_PING:
        r.n_values = 3;
        r.values[0].i = f->seq;
        r.values[1].i = 1; /* a follower board */
        r.values[2].i = m->values[0].i;
        r.tail_len = m->tail_len;
        memcpy(r.tail, m->tail, m->tail_len);
        tc_endpoint_send(&b->ep, TC_PONG, TC_FLAG_RESPONSE, &r);
        return 0;
    case TC_CONFIG_GET:
        if (m->values[0].i >= FOLLOWER_DRIVES) return TC_E_OUT_OF_RANGE;
        drive_config(b, f->seq, (int)m->values[0].i);
        return 0;
    case TC_FOLLOWER_SETPOINT:
        for (int i = 0; i < 15; i++) {
            float v = m->values[i].f;
            if (v != v || v > 1e30f || v < -1e30f) {
                *detail = (uint8_t)(i / 5);
                return TC_E_OUT_OF_RANGE;
            }
        }
        for (int i = 0; i < FOLLOWER_DRIVES; i++) b->position[i] = m->values[i].f;
        b->grippers = (uint8_t)m->values[15].i;
        b->applied_seq = f->seq;
        return 0;
    case TC_HOLD:
        return 0;
    default:
        return TC_E_UNKNOWN_TYPE;
    }
}

static void send_state(board *b, uint32_t t_us) {
    tc_message s;
    s.tail_len = 0;
    s.n_values = 17;
    s.values[0].i = t_us;
    s.values[1].i = b->applied_seq;
    for (int i = 0; i < FOLLOWER_DRIVES; i++) {
        float c = b->position[i] / FOLLOWER_COUNT_SIZE[i];
        s.values[2 + i].i = (int32_t)(c < 0 ? c - 0.5f : c + 0.5f);
        s.values[7 + i].i = 4; /* homed */
    }
    s.values[12].i = (b->grippers & 2) ? 2 << 2 : 0; /* forward CLOSED when commanded: an instant gripper */
    s.values[13].i = 0;
    s.values[14].i = 7; /* DONE */
    s.values[15].i = 0;
    s.values[16].i = 0;
    tc_endpoint_send(&b->ep, TC_FOLLOWER_STATE, 0, &s);
}

static uint32_t micros(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u);
}

static int board_mode(void) {
    board b;
    memset(&b, 0, sizeof b);
    tc_endpoint_init(&b.ep, write_all, on_message, &b);
    uint32_t next = micros();
    for (;;) {
        struct pollfd p = {STDIN_FILENO, POLLIN, 0};
        int wait_ms = (int)((int32_t)(next - micros()) / 1000);
        if (poll(&p, 1, wait_ms > 0 ? wait_ms : 0) > 0) {
            uint8_t buf[256];
            ssize_t n = read(STDIN_FILENO, buf, sizeof buf);
            if (n <= 0) return 0;
            tc_endpoint_receive(&b.ep, buf, (size_t)n);
        }
        if ((int32_t)(micros() - next) >= 0) {
            send_state(&b, micros());
            next += 1000u;
        }
    }
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "decode") == 0) return decode_mode();
    if (argc == 2 && strcmp(argv[1], "encode") == 0) return encode_mode();
    if (argc == 2 && strcmp(argv[1], "board") == 0) return board_mode();
    fprintf(stderr, "usage: board_host decode|encode|board\n");
    return 2;
}
