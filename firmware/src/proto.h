/*
 * Protocol v2 codec of the flapwing rig, device side (docs/rig-protocol.md is the contract).
 * v2 (issue 31): HELLO carries the reset reason; NACK BAD_VALUE; MOTOR / TARE field domains are
 * the device's to check and answer (NACK), not the decoder's. Frames of version 1 are decoded
 * too (their layouts are those of v2 but for HELLO's last byte).
 *
 * No hardware access: this file compiles for the AVR and, unchanged, for the host (the
 * golden-bytes test compiles it with cc and compares its bytes with flapwing_rig.protocol).
 * All multi-byte fields are little-endian; frames are 10 bytes of overhead plus the payload.
 */
#ifndef FLAPWING_PROTO_H
#define FLAPWING_PROTO_H

#include <stdint.h>

#define PROTO_VERSION 2u
#define PROTO_VERSION_MIN 1u /* oldest version decoded */
#define PROTO_SYNC0 0xA5u
#define PROTO_SYNC1 0x5Au
#define PROTO_HEADER 8u
#define PROTO_CRC 2u
#define PROTO_MAX_PAYLOAD 64u
#define PROTO_MAX_FRAME (PROTO_HEADER + PROTO_MAX_PAYLOAD + PROTO_CRC)

/* Frame types (section 4); bit 7 set = host -> device. */
enum {
    FT_HELLO = 0x01,
    FT_SAMPLE = 0x02,
    FT_ACK = 0x03,
    FT_NACK = 0x04,
    FT_MOTOR = 0x81,
    FT_TARE = 0x82,
    FT_HEARTBEAT = 0x83,
    FT_GET_VERSION = 0x84,
};

/* Payload sizes [bytes] (fixed per type in v1). */
#define PL_HELLO 35u
#define PL_HELLO_V1 34u
#define PL_SAMPLE 26u
#define PL_ACK 3u
#define PL_NACK 4u
#define PL_MOTOR 9u
#define PL_TARE 2u
#define PL_HEARTBEAT 4u
#define PL_GET_VERSION 0u

/* NACK reasons. */
enum {
    NACK_OUT_OF_RANGE = 1,
    NACK_BAD_MODE = 2,
    NACK_BUSY = 3,
    NACK_UNSUPPORTED = 4,
    NACK_FAULT = 5,
    NACK_BAD_VALUE = 6, /* v2: NaN or inf in a field */
};

/* HELLO reset_reason bits (v2): the chip's MCUSR at start-up; 0 = not known (a bootloader
 * that clears MCUSR, or a v1 device). */
#define RESET_POWER_ON (1u << 0)
#define RESET_EXTERNAL (1u << 1)
#define RESET_BROWN_OUT (1u << 2)
#define RESET_WATCHDOG (1u << 3)
#define RESET_JTAG (1u << 4)

/* Motor modes. */
enum { MODE_STOP = 0, MODE_VOLTAGE = 1, MODE_FREQUENCY = 2 };

/* Status word bits. */
#define ST_MOTOR_ENABLED (1u << 0)
#define ST_WATCHDOG_TRIPPED (1u << 1)
#define ST_SATURATION_X (1u << 2)
#define ST_SATURATION_Z (1u << 3)
#define ST_STALL (1u << 4)
#define ST_OVER_FORCE (1u << 5)
#define ST_OVER_CURRENT (1u << 6)
#define ST_RAMPING (1u << 7)
#define ST_TARE_ACTIVE (1u << 8)
#define ST_TARED (1u << 9)
#define ST_TX_OVERRUN (1u << 10)
#define ST_LATCHED (ST_WATCHDOG_TRIPPED | ST_STALL | ST_OVER_FORCE | ST_OVER_CURRENT)

/* HELLO capability bits. */
#define CAP_DEVICE_TARE (1u << 0)
#define CAP_FREQUENCY_MODE (1u << 1)
#define CAP_WATCHDOG (1u << 2)
#define CAP_CURRENT_SENSE (1u << 3)

typedef struct {
    uint8_t firmware[3];
    uint32_t device_id;
    uint16_t sample_rate_hz;
    uint16_t watchdog_ms;
    uint32_t load_full_scale_counts;
    uint8_t tach_pulses_per_rev;
    uint8_t capabilities;
    char model[16]; /* ASCII, NUL-padded */
    uint8_t reset_reason; /* v2: RESET_* bits */
} proto_hello_t;

typedef struct {
    uint32_t device_time_us;
    int32_t load_x_counts;
    int32_t load_z_counts;
    int16_t flap_counts;
    uint16_t tach_count;
    uint32_t tach_period_us;
    int16_t motor_voltage_mv;
    int16_t motor_current_ma;
    uint16_t status;
} proto_sample_t;

/* A decoded host command. */
typedef struct {
    uint8_t type;
    uint16_t seq;
    uint8_t mode;        /* MOTOR */
    float value;         /* MOTOR [V or Hz] */
    float ramp_rate;     /* MOTOR [V/s or Hz/s] */
    uint16_t samples;    /* TARE */
    uint32_t token;      /* HEARTBEAT */
} proto_command_t;

/* Rejection reasons, in the order of docs/rig-protocol.md section 3. */
enum {
    REJ_BAD_VERSION = 0,
    REJ_BAD_LENGTH,
    REJ_BAD_CRC,
    REJ_TRUNCATED,
    REJ_UNKNOWN_TYPE,
    REJ_BAD_PAYLOAD,
    REJ_COUNT
};

/* Decoder counters (the host's StreamDecoder counts the same quantities). */
typedef struct {
    uint32_t rejected[REJ_COUNT];
    uint32_t frames;
    uint32_t bytes_in;
    uint32_t bytes_accepted;
    uint32_t bytes_skipped;
} proto_rx_stats_t;

/* Incremental device-side decoder: never locks up on any input. */
typedef struct {
    uint8_t buf[PROTO_MAX_FRAME + 8];
    uint8_t len;
    proto_rx_stats_t stats;
} proto_decoder_t;

/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout), table driven. */
uint16_t proto_crc16(const uint8_t *data, uint16_t n, uint16_t crc);
uint16_t proto_crc16_init(void);

/* Encoders: write a whole frame into out (at least PROTO_MAX_FRAME bytes); return its size. */
uint8_t proto_encode_hello(uint8_t *out, uint16_t seq, const proto_hello_t *h);
uint8_t proto_encode_sample(uint8_t *out, uint16_t seq, const proto_sample_t *s);
uint8_t proto_encode_ack(uint8_t *out, uint16_t seq, uint8_t cmd_type, uint16_t cmd_seq);
uint8_t proto_encode_nack(uint8_t *out, uint16_t seq, uint8_t cmd_type, uint16_t cmd_seq,
                          uint8_t reason);

/* Payload size of a known frame type in protocol v2, or -1 if unknown. */
int8_t proto_payload_size(uint8_t type);
/* ... in a given version (HELLO differs between v1 and v2). */
int8_t proto_payload_size_v(uint8_t version, uint8_t type);

void proto_decoder_init(proto_decoder_t *d);
/* Called for every accepted host command frame. Device -> host frames that arrive at the
 * device are validated and counted as frames like any other, but not passed on. */
typedef void (*proto_command_cb)(const proto_command_t *cmd, void *ctx);
/* Feed one byte (the decision rules are those of the host's StreamDecoder fed byte by byte).
 * Returns the number of candidate frames whose CRC it checked (the costly part, ~20 cycles a
 * byte on the AVR): the firmware stops decoding for the tick after that work. */
uint8_t proto_decoder_feed(proto_decoder_t *d, uint8_t byte, proto_command_cb cb, void *ctx);

#endif
