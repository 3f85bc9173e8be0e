/*
 * The firmware's codec (src/proto.c) compiled for the host, driven line by line from stdin, for
 * the golden-bytes test against flapwing_rig.protocol (tests/unit/rig/test_firmware_codec.py).
 *
 *   hello SEQ FW0 FW1 FW2 DEVICE_ID RATE WATCHDOG_MS FULL_SCALE PPR CAPS MODEL [RESET]
 *                                                                               -> frame hex
 *   sample SEQ T_US X Z FLAP TACH PERIOD MV MA STATUS                          -> frame hex
 *   ack SEQ TYPE CMD_SEQ / nack SEQ TYPE CMD_SEQ REASON                        -> frame hex
 *   crc HEX                                                                    -> crc (decimal)
 *   decode HEX  -> one line per accepted host command ("cmd TYPE SEQ MODE VALUE RAMP SAMPLES
 *                  TOKEN"), then "stats" with the decoder counters (bytes fed one at a time)
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proto.h"

static void print_hex(const uint8_t *b, unsigned n) {
    for (unsigned i = 0; i < n; i++) printf("%02x", b[i]);
    printf("\n");
}

static unsigned parse_hex(const char *s, uint8_t *out, unsigned cap) {
    unsigned n = 0;
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1) break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void on_command(const proto_command_t *c, void *ctx) {
    (void)ctx;
    printf("cmd %u %u %u %.9g %.9g %u %lu\n", c->type, c->seq, c->mode, (double)c->value,
           (double)c->ramp_rate, c->samples, (unsigned long)c->token);
}

int main(void) {
    static char line[1 << 20];
    static uint8_t bytes[1 << 19];
    uint8_t frame[PROTO_MAX_FRAME];
    while (fgets(line, sizeof line, stdin)) {
        char *nl = strchr(line, '\n');
        if (nl) *nl = 0;
        char op[16] = {0};
        if (sscanf(line, "%15s", op) != 1) continue;
        const char *rest = line + strlen(op);
        if (!strcmp(op, "hello")) {
            proto_hello_t h;
            unsigned seq, f0, f1, f2, ppr, caps, rate, wd, reset = 0;
            unsigned long id, fs;
            char model[17] = {0};
            memset(&h, 0, sizeof h);
            if (sscanf(rest, "%u %u %u %u %lu %u %u %lu %u %u %16s %u", &seq, &f0, &f1, &f2, &id,
                       &rate, &wd, &fs, &ppr, &caps, model, &reset) < 10) {
                printf("error\n");
                continue;
            }
            h.firmware[0] = (uint8_t)f0;
            h.firmware[1] = (uint8_t)f1;
            h.firmware[2] = (uint8_t)f2;
            h.device_id = (uint32_t)id;
            h.sample_rate_hz = (uint16_t)rate;
            h.watchdog_ms = (uint16_t)wd;
            h.load_full_scale_counts = (uint32_t)fs;
            h.tach_pulses_per_rev = (uint8_t)ppr;
            h.capabilities = (uint8_t)caps;
            memcpy(h.model, model, strlen(model));
            h.reset_reason = (uint8_t)reset;
            print_hex(frame, proto_encode_hello(frame, (uint16_t)seq, &h));
        } else if (!strcmp(op, "sample")) {
            proto_sample_t s;
            unsigned seq, tc, st;
            unsigned long t, tp;
            long x, z;
            int flap, mv, ma;
            if (sscanf(rest, "%u %lu %ld %ld %d %u %lu %d %d %u", &seq, &t, &x, &z, &flap, &tc, &tp,
                       &mv, &ma, &st) != 10) {
                printf("error\n");
                continue;
            }
            s.device_time_us = (uint32_t)t;
            s.load_x_counts = (int32_t)x;
            s.load_z_counts = (int32_t)z;
            s.flap_counts = (int16_t)flap;
            s.tach_count = (uint16_t)tc;
            s.tach_period_us = (uint32_t)tp;
            s.motor_voltage_mv = (int16_t)mv;
            s.motor_current_ma = (int16_t)ma;
            s.status = (uint16_t)st;
            print_hex(frame, proto_encode_sample(frame, (uint16_t)seq, &s));
        } else if (!strcmp(op, "ack") || !strcmp(op, "nack")) {
            unsigned seq, type, cseq, reason = 0;
            if (sscanf(rest, "%u %u %u %u", &seq, &type, &cseq, &reason) < 3) {
                printf("error\n");
                continue;
            }
            unsigned n = op[0] == 'a'
                             ? proto_encode_ack(frame, (uint16_t)seq, (uint8_t)type, (uint16_t)cseq)
                             : proto_encode_nack(frame, (uint16_t)seq, (uint8_t)type,
                                                 (uint16_t)cseq, (uint8_t)reason);
            print_hex(frame, n);
        } else if (!strcmp(op, "crc")) {
            while (*rest == ' ') rest++;
            unsigned n = parse_hex(rest, bytes, sizeof bytes);
            printf("%u\n", proto_crc16(bytes, (uint16_t)n, proto_crc16_init()));
        } else if (!strcmp(op, "decode")) {
            while (*rest == ' ') rest++;
            unsigned n = parse_hex(rest, bytes, sizeof bytes);
            static proto_decoder_t d;
            proto_decoder_init(&d);
            for (unsigned i = 0; i < n; i++) proto_decoder_feed(&d, bytes[i], on_command, NULL);
            const proto_rx_stats_t *st = &d.stats;
            printf("stats %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %u\n",
                   (unsigned long)st->rejected[0], (unsigned long)st->rejected[1],
                   (unsigned long)st->rejected[2], (unsigned long)st->rejected[3],
                   (unsigned long)st->rejected[4], (unsigned long)st->rejected[5],
                   (unsigned long)st->frames, (unsigned long)st->bytes_in,
                   (unsigned long)st->bytes_accepted, (unsigned long)st->bytes_skipped, d.len);
        } else {
            printf("error unknown op %s\n", op);
        }
        fflush(stdout);
    }
    return 0;
}
