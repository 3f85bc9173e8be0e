/*
 * flapwing_simavr: run the rig firmware's ELF on an emulated ATmega2560 (libsimavr), in real time.
 *
 *   - UART0 <-> a pseudo-terminal (symlink at --link): a bridge on the simulation thread with
 *     large ring buffers (simavr's stock uart_pty part drops bytes when its thread is late).
 *   - Bench physics stays in Python (flapwing_rig.devices.mcu_physics): over the stream socket
 *     --phys-fd the harness sends, per batch of --batch sample slots, what the firmware drives
 *     (PWM duty at the timer's compare register, driver enable pin) and receives the sensor
 *     inputs of a later batch (load ADC counts, flap encoder angle, tachometer count, supply /
 *     motor voltage, motor current). Inputs run --lead batches ahead, so the Python side has
 *     that much slack before the harness waits for it.
 *   - The board around the chip: an ADS131M02 load ADC and an AS5048A flap encoder on SPI
 *     (data frames only), the analog front end (dividers, current amplifier) on ADC0-2, the
 *     tachometer's pulses on INT0 (PD0) (docs/bench-hardware.md; constants match firmware/src/config.h).
 *   - Pacing: simavr's own sleep is replaced; each batch is held to the wall clock
 *     (absolute schedule, so a late batch is caught up, never skipped).
 *   - Events (JSON lines on stdout): ready, motor_on, motor_off (with the time since the last
 *     host byte), stats (firmware diagnostics read from RAM at --diag-addr), late, reset
 *     (SIGUSR2 resets the chip as its RESET pin would: MCUSR EXTRF).
 *
 * Message layouts (little-endian, native structs below): Python -> harness: in_msg_t per batch;
 * harness -> Python: out_msg_t per batch.
 */
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_spi.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#include "proto.h" /* the firmware's own decoder, to time the last valid host frame */

#define MAX_BATCH 64
/* ATmega2560 data-space addresses (avr/iomxx0_1.h) */
#define A_DDRE 0x2D
#define A_TCCR3A 0x90
#define A_ICR3L 0x96
#define A_OCR3AL 0x98
#define A_PORTH 0x102
#define COM3A1_BIT 7
#define PWM_PIN_E 3
#define EN_PIN_H 4
/* board front end, as firmware/src/config.h */
#define VDIV_NUM 57
#define VDIV_DEN 10

typedef struct {
    int32_t load_x;     /* ADC counts, channel 0 */
    int32_t load_z;     /* ADC counts, channel 1 */
    int32_t flap;       /* encoder counts (signed; sent as a 14-bit angle) */
    int32_t tach_count; /* cumulative pulses at the end of the slot */
    int32_t supply_mv;  /* supply voltage [mV] */
    int32_t motor_mv;   /* motor terminal voltage [mV] */
    int32_t current_ma; /* motor current [mA] */
} in_slot_t;

typedef struct {
    uint32_t batch;
    uint32_t n;
    in_slot_t slot[MAX_BATCH];
} in_msg_t;

typedef struct {
    int32_t duty_ppm; /* PWM duty x 1e6 (0 when the output or the driver is off) */
    int32_t enabled;  /* driver enable pin */
} out_slot_t;

typedef struct {
    uint32_t batch;
    uint32_t n;
    out_slot_t slot[MAX_BATCH];
} out_msg_t;

/* ------------------------------------------------------------------ byte rings */
typedef struct {
    uint8_t *buf;
    size_t size, head, tail; /* head: write, tail: read */
    uint64_t dropped;
} ring_t;

static void ring_init(ring_t *r, size_t size) {
    r->buf = malloc(size);
    r->size = size;
    r->head = r->tail = 0;
    r->dropped = 0;
    if (!r->buf) {
        perror("malloc");
        exit(1);
    }
}
static size_t ring_used(const ring_t *r) { return (r->head + r->size - r->tail) % r->size; }
static void ring_put(ring_t *r, uint8_t b) {
    size_t next = (r->head + 1) % r->size;
    if (next == r->tail) {
        r->dropped++;
        return;
    }
    r->buf[r->head] = b;
    r->head = next;
}

/* ------------------------------------------------------------------ state */
static avr_t *avr;
static ring_t to_host, from_host;
static int pty_master = -1, pty_slave = -1;
static char pty_name[256];
static int xon = 1;
static avr_irq_t *uart_in;
static avr_irq_t *spi_in;
static avr_irq_t *adc_irq[3];
static avr_irq_t *tach_irq;
static double last_host_byte_s = -1.0;
static double last_host_frame_s = -1.0; /* last valid MOTOR or HEARTBEAT (feeds the watchdog) */
static proto_decoder_t host_decoder;

static double sim_s(void);

/* Does this host frame feed the device watchdog (protocol 5.1)? HEARTBEAT, STOP, and a MOTOR
 * command the firmware accepts (limits of firmware/src/config.h); a refused MOTOR does not. */
static int feeds_watchdog(const proto_command_t *c) {
    if (c->type == FT_HEARTBEAT) return 1;
    if (c->type != FT_MOTOR) return 0;
    if (c->mode == MODE_STOP) return 1;
    /* both limits are 12 (V or Hz) and 100 (V/s or Hz/s); NaN fails every comparison */
    return (c->mode == MODE_VOLTAGE || c->mode == MODE_FREQUENCY) && c->value >= 0.0f &&
           c->value <= 12.0f && c->ramp_rate > 0.0f && c->ramp_rate <= 100.0f;
}

static void on_host_command(const proto_command_t *c, void *ctx) {
    (void)ctx;
    if (feeds_watchdog(c)) last_host_frame_s = sim_s();
}
static uint64_t host_bytes, device_bytes;
static volatile sig_atomic_t stop_requested;
static volatile sig_atomic_t reset_requested; /* SIGUSR2: an external reset (the RESET pin) */
static double physics_wait_s; /* wall time spent waiting for the physics side */
static avr_cycle_count_t sleep_cycles; /* AVR cycles spent asleep (idle between ticks) */

/* SPI slaves */
static uint8_t spi_frame[12];
static int spi_len, spi_pos;
static int cs_adc = 1, cs_enc = 1;
static int32_t cur_x, cur_z, cur_flap;

static double sim_s(void) { return (double)avr->cycle / (double)avr->frequency; }

static double wall_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* ------------------------------------------------------------------ the device's stream
 * What the chip sends, framed as it leaves the UART (the firmware's frames are well formed; a
 * frame is taken at its last byte): SAMPLE count and longest gap between two SAMPLEs (simulated
 * time, per stats period), HELLOs, resets (a HELLO of sequence number 0 after the first frame),
 * and the device clock against simulated time (device_time_us of the SAMPLEs since the last
 * reset). This is how the fuzz benchmark measures the chip without the host's scheduling in it. */
static struct {
    uint8_t buf[PROTO_MAX_FRAME];
    unsigned len, need;
    uint64_t samples, hellos, resets, frames;
    double last_sample_s, max_gap_s; /* max_gap_s: since the last stats event */
    int have_clock;
    double clock_t0_s, clock_t_s;   /* simulated time of the first / last SAMPLE since reset */
    uint64_t clock_dev0_us, clock_dev_us; /* their device_time_us (unwrapped) */
    uint32_t last_dev_us;
    uint8_t last_reset_reason;
} dev;

static void on_device_frame(const uint8_t *f, unsigned n) {
    double t = sim_s();
    uint8_t type = f[3];
    uint16_t seq = (uint16_t)(f[4] | (f[5] << 8));
    dev.frames++;
    if (type == FT_HELLO) {
        dev.hellos++;
        if (seq == 0 && dev.frames > 1) {
            dev.resets++;
            dev.have_clock = 0;
        }
        if (n >= PROTO_HEADER + 35u) dev.last_reset_reason = f[PROTO_HEADER + 34];
    } else if (type == FT_SAMPLE && n >= PROTO_HEADER + 4u) {
        const uint8_t *p = f + PROTO_HEADER;
        uint32_t us = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
                      ((uint32_t)p[3] << 24);
        if (dev.samples && t - dev.last_sample_s > dev.max_gap_s) dev.max_gap_s = t - dev.last_sample_s;
        dev.samples++;
        dev.last_sample_s = t;
        if (!dev.have_clock) {
            dev.have_clock = 1;
            dev.clock_t0_s = t;
            dev.clock_dev0_us = dev.clock_dev_us = us;
        } else {
            dev.clock_dev_us += (uint32_t)(us - dev.last_dev_us); /* unwrap */
        }
        dev.last_dev_us = us;
        dev.clock_t_s = t;
    }
}

static void track_device_byte(uint8_t b) {
    if (dev.len == 0 && b != PROTO_SYNC0) return;
    if (dev.len == 1 && b != PROTO_SYNC1) {
        dev.len = b == PROTO_SYNC0 ? 1 : 0;
        return;
    }
    dev.buf[dev.len++] = b;
    if (dev.len == PROTO_HEADER) {
        unsigned length = (unsigned)(dev.buf[6] | (dev.buf[7] << 8));
        if (length > PROTO_MAX_PAYLOAD) {
            dev.len = 0;
            return;
        }
        dev.need = PROTO_HEADER + length + PROTO_CRC;
    }
    if (dev.len > PROTO_HEADER && dev.len == dev.need) {
        uint16_t crc = proto_crc16(dev.buf + 2, (uint16_t)(dev.len - 4), 0xFFFFu);
        if (crc == (uint16_t)(dev.buf[dev.len - 2] | (dev.buf[dev.len - 1] << 8))) {
            on_device_frame(dev.buf, dev.len);
            dev.len = 0;
            return;
        }
        /* a frame cut by a reset of the chip: resume at the next sync pair inside it */
        unsigned i = 1;
        while (i + 1 < dev.len && !(dev.buf[i] == PROTO_SYNC0 && dev.buf[i + 1] == PROTO_SYNC1)) i++;
        unsigned keep = i + 1 < dev.len ? dev.len - i : 0;
        memmove(dev.buf, dev.buf + i, keep);
        dev.len = 0;
        uint8_t again[PROTO_MAX_FRAME];
        memcpy(again, dev.buf, keep);
        for (unsigned j = 0; j < keep; j++) track_device_byte(again[j]);
    }
}

static void on_uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    ring_put(&to_host, (uint8_t)value);
    device_bytes++;
    track_device_byte((uint8_t)value);
}

/* Host bytes go to simavr's UART while it signals XON (its receive FIFO, 64 bytes, delivers
 * them at the line rate). This is flow control the board's USB bridge does not have: where the
 * chip's UART would overrun and drop bytes, the emulated one holds them back, at most the
 * from_host ring's 8 KiB, then they are dropped (from_host_dropped). The firmware's own receive
 * budget and ring (fw_diag) are what bound its work either way. */
static void feed_uart(void) {
    while (xon && ring_used(&from_host)) {
        uint8_t b = from_host.buf[from_host.tail];
        from_host.tail = (from_host.tail + 1) % from_host.size;
        host_bytes++;
        last_host_byte_s = sim_s();
        proto_decoder_feed(&host_decoder, b, on_host_command, NULL);
        avr_raise_irq(uart_in, b);
    }
}

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    xon = 1;
    feed_uart();
}

static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    xon = 0;
}

static void put24(uint8_t *p, int32_t v) {
    uint32_t u = (uint32_t)v & 0xFFFFFFu;
    p[0] = (uint8_t)(u >> 16);
    p[1] = (uint8_t)(u >> 8);
    p[2] = (uint8_t)u;
}

static int32_t clamp24(int32_t v) {
    if (v > 8388607) return 8388607;
    if (v < -8388608) return -8388608;
    return v;
}

/* Chip selects: load the selected slave's reply when its CS falls. */
static void on_cs_adc(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (cs_adc && !value) {
        memset(spi_frame, 0, sizeof spi_frame);
        spi_frame[0] = 0x05; /* STATUS: DRDY0 | DRDY1 set (data words follow) */
        spi_frame[1] = 0x03;
        put24(spi_frame + 3, clamp24(cur_x));
        put24(spi_frame + 6, clamp24(cur_z));
        spi_len = 12;
        spi_pos = 0;
    }
    cs_adc = (int)value;
}

static void on_cs_enc(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (cs_enc && !value) {
        uint16_t v = (uint16_t)(cur_flap & 0x3FFF);
        uint16_t parity = 0;
        for (uint16_t m = v; m; m >>= 1) parity ^= (uint16_t)(m & 1u);
        v |= (uint16_t)(parity << 15); /* even parity over the 16 bits */
        spi_frame[0] = (uint8_t)(v >> 8);
        spi_frame[1] = (uint8_t)v;
        spi_len = 2;
        spi_pos = 0;
    }
    cs_enc = (int)value;
}

/* SPI transfer timing. simavr 1.6 completes every SPI byte 100 us after the SPDR write,
 * whatever the clock (14 bytes per sample would take 1.4 ms of the 0.5 ms tick). The harness
 * hooks the SPDR write (shared with simavr's handler) and completes the byte after the real
 * duration instead: 8 bits at f_cpu / 2 = 16 cycles. simavr's late completion that follows the
 * last byte of a burst only sets SPIF again, which the next SPDR write clears. */
#define A_SPDR 0x4E
#define SPI_BYTE_CYCLES 16

static uint8_t spi_reply;

static avr_cycle_count_t spi_done(struct avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)when;
    (void)param;
    avr_raise_irq(spi_in, spi_reply);
    return 0;
}

static void on_spdr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param) {
    (void)addr;
    (void)v; /* MOSI byte: the emulated slaves only answer data reads */
    (void)param;
    spi_reply = 0xFF; /* nobody selected: MISO pulled up */
    if ((!cs_adc || !cs_enc) && spi_pos < spi_len) spi_reply = spi_frame[spi_pos++];
    avr_cycle_timer_register(a, SPI_BYTE_CYCLES, spi_done, NULL);
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    (void)a;
    /* Pacing is done per batch against the wall clock. simavr skips the sleep's cycles in the
     * same avr_run call as the SLEEP instruction, right after this hook: count them here (the
     * state before a call does not tell, so counting by it reported the chip ~100 % busy). */
    sleep_cycles += how_long;
}

static void on_reset_signal(int sig) {
    (void)sig;
    reset_requested = 1;
}

static void on_signal(int sig) {
    (void)sig;
    stop_requested = 1;
}

/* ------------------------------------------------------------------ pty */
static void open_pty(const char *link) {
    char *name = pty_name;
    if (openpty(&pty_master, &pty_slave, name, NULL, NULL) < 0) {
        perror("openpty");
        exit(1);
    }
    struct termios tio;
    tcgetattr(pty_slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(pty_slave, TCSANOW, &tio);
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    if (link && *link) {
        char tmp[4096];
        snprintf(tmp, sizeof tmp, "%s.tmp", link);
        unlink(tmp);
        if (symlink(name, tmp) < 0 || rename(tmp, link) < 0) {
            fprintf(stderr, "flapwing_simavr: cannot create the link %s -> %s: %s\n", link, name,
                    strerror(errno));
            exit(1);
        }
    }
    printf("{\"event\": \"pty\", \"path\": \"%s\", \"link\": \"%s\"}\n", name, link ? link : "");
    fflush(stdout);
}

static void service_pty(void) {
    uint8_t buf[4096];
    for (;;) {
        ssize_t n = read(pty_master, buf, sizeof buf);
        if (n <= 0) break;
        for (ssize_t i = 0; i < n; i++) ring_put(&from_host, buf[i]);
    }
    feed_uart();
    while (ring_used(&to_host)) {
        size_t tail = to_host.tail;
        size_t chunk = to_host.head >= tail ? to_host.head - tail : to_host.size - tail;
        ssize_t n = write(pty_master, to_host.buf + tail, chunk);
        if (n <= 0) break; /* host not reading: keep the bytes in the (large) ring */
        to_host.tail = (tail + (size_t)n) % to_host.size;
    }
}

/* ------------------------------------------------------------------ physics link */
static int read_full(int fd, void *buf, size_t n) {
    uint8_t *p = buf;
    while (n) {
        ssize_t r = read(fd, p, n);
        if (r < 0 && errno == EINTR) {
            if (stop_requested) return -1;
            continue;
        }
        if (r <= 0) return -1;
        p += r;
        n -= (size_t)r;
    }
    return 0;
}

static int write_full(int fd, const void *buf, size_t n) {
    const uint8_t *p = buf;
    while (n) {
        ssize_t r = write(fd, p, n);
        if (r < 0 && errno == EINTR) continue;
        if (r <= 0) return -1;
        p += r;
        n -= (size_t)r;
    }
    return 0;
}

static uint32_t read_u32(uint32_t addr) {
    uint32_t v = 0;
    for (int i = 3; i >= 0; i--) v = (v << 8) | avr->data[addr + (uint32_t)i];
    return v;
}

static avr_cycle_count_t window_cycle0, window_sleep0; /* busy fraction since the last stats */
static int32_t last_duty_ppm; /* the PWM duty at the driver in the last slot */

static void print_stats(uint32_t diag) {
    printf("{\"event\": \"stats\", \"t_s\": %.6f, \"host_bytes\": %llu, \"device_bytes\": %llu, "
           "\"to_host_dropped\": %llu, \"from_host_dropped\": %llu, "
           "\"physics_wait_s\": %.3f, \"cpu_busy\": %.4f, \"cpu_busy_window\": %.4f",
           sim_s(), (unsigned long long)host_bytes, (unsigned long long)device_bytes,
           (unsigned long long)to_host.dropped, (unsigned long long)from_host.dropped, physics_wait_s,
           avr->cycle ? 1.0 - (double)sleep_cycles / (double)avr->cycle : 0.0,
           avr->cycle > window_cycle0
               ? 1.0 - (double)(sleep_cycles - window_sleep0) / (double)(avr->cycle - window_cycle0)
               : 0.0);
    window_cycle0 = avr->cycle;
    window_sleep0 = sleep_cycles;
    printf(", \"duty\": %.6f", last_duty_ppm * 1e-6);
    double span = dev.clock_t_s - dev.clock_t0_s;
    printf(", \"device\": {\"samples\": %llu, \"hellos\": %llu, \"resets\": %llu, "
           "\"max_sample_gap_ms\": %.3f, \"last_sample_s\": %.6f, \"clock_span_s\": %.6f, "
           "\"clock_ratio\": %.7f, \"reset_reason\": %u}",
           (unsigned long long)dev.samples, (unsigned long long)dev.hellos,
           (unsigned long long)dev.resets, dev.max_gap_s * 1e3, dev.last_sample_s, span,
           span > 0.0 ? (double)(dev.clock_dev_us - dev.clock_dev0_us) * 1e-6 / span : 0.0,
           dev.last_reset_reason);
    dev.max_gap_s = 0.0;
    if (diag) {
        static const char *names[] = {"bad_version", "bad_length", "bad_crc", "truncated",
                                      "unknown_type", "bad_payload", "frames", "bytes_in",
                                      "bytes_accepted", "bytes_skipped", "frames_dropped",
                                      "encoder_errors", "rx_overflows", "ticks", "ticks_missed",
                                      "rx_filtered", "rx_overruns", "rx_throttled",
                                      "adc_overruns", "watchdog_trips", "reset_flags",
                                      "tick_cycles_max", "tick_cycles_avg"};
        printf(", \"firmware\": {");
        for (unsigned i = 0; i < sizeof names / sizeof names[0]; i++) {
            printf("%s\"%s\": %lu", i ? ", " : "", names[i],
                   (unsigned long)read_u32(diag + 4u * i));
        }
        printf("}");
    }
    printf("}\n");
    fflush(stdout);
}

static void sleep_s(double s) {
    struct timespec ts = {(time_t)s, (long)((s - (double)(time_t)s) * 1e9)};
    nanosleep(&ts, NULL);
}

static void usage(void) {
    fprintf(stderr,
            "usage: flapwing_simavr --elf FILE --link PATH --phys-fd FD [--batch N] [--lead N]\n"
            "                       [--sample-rate HZ] [--diag-addr ADDR] [--stats-period-s S]\n"
            "                       [--max-catch-up R]   (after a late batch, catch up at most\n"
            "                       R x real time; default 1.5)\n"
            "                       [--free-run]   (no real-time pacing: for benchmarks)\n"
            "Runs the firmware ELF on an emulated ATmega2560 at 16 MHz in real time; see the\n"
            "header of firmware/harness/harness.c and firmware/README.md.\n");
}

int main(int argc, char **argv) {
    const char *elf = NULL, *link = NULL;
    int phys_fd = -1, batch = 8, lead = 3, rate = 2000;
    uint32_t diag = 0;
    double stats_period = 1.0;
    int realtime = 1;
    double max_catch_up = 1.5;
    static struct option opts[] = {
        {"elf", required_argument, 0, 'e'},        {"link", required_argument, 0, 'l'},
        {"phys-fd", required_argument, 0, 'p'},    {"batch", required_argument, 0, 'b'},
        {"lead", required_argument, 0, 'L'},       {"sample-rate", required_argument, 0, 'r'},
        {"diag-addr", required_argument, 0, 'd'},  {"stats-period-s", required_argument, 0, 's'},
        {"free-run", no_argument, 0, 'f'},         {"help", no_argument, 0, 'h'},
        {"max-catch-up", required_argument, 0, 'm'},
        {0, 0, 0, 0}};
    int c;
    while ((c = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        switch (c) {
        case 'e': elf = optarg; break;
        case 'l': link = optarg; break;
        case 'p': phys_fd = atoi(optarg); break;
        case 'b': batch = atoi(optarg); break;
        case 'L': lead = atoi(optarg); break;
        case 'r': rate = atoi(optarg); break;
        case 'd': diag = (uint32_t)strtoul(optarg, NULL, 0); break;
        case 's': stats_period = atof(optarg); break;
        case 'f': realtime = 0; break;
        case 'm': max_catch_up = atof(optarg); break;
        case 'h': usage(); return 0;
        default: usage(); return 2;
        }
    }
    if (!elf || phys_fd < 0 || batch < 1 || batch > MAX_BATCH || lead < 1 || rate < 1 ||
        rate > 10000 || !(max_catch_up >= 1.0 && max_catch_up <= 100.0)) {
        fprintf(stderr, "flapwing_simavr: --elf and --phys-fd are required; --batch in [1, %d], "
                        "--lead >= 1, --sample-rate in [1, 10000], --max-catch-up in [1, 100]\n",
                MAX_BATCH);
        usage();
        return 2;
    }
    if (diag >= 0x800000u) diag -= 0x800000u; /* avr-nm prints SRAM symbols at 0x800000 + addr */
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    signal(SIGUSR2, on_reset_signal);
    signal(SIGPIPE, SIG_IGN);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "flapwing_simavr: cannot read the firmware ELF %s\n", elf);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) {
        fprintf(stderr, "flapwing_simavr: simavr has no atmega2560 core\n");
        return 1;
    }
    avr_init(avr);
    avr->frequency = 16000000;
    avr->log = LOG_ERROR; /* simavr's own messages to stdout would mix with the events */
    avr_load_firmware(avr, &fw);
    avr->frequency = 16000000;
    avr->sleep = no_sleep;
    /* The board runs at 5 V and the firmware's ADC reference is AVcc (simavr's default
     * supplies are not 5 V): without this every analog reading is off by their ratio. */
    avr->vcc = avr->avcc = avr->aref = 5000;
    avr->log = LOG_ERROR;

    ring_init(&to_host, 4u << 20);
    /* 8 KiB towards the chip: the board's USB bridge does not hold back what the chip's UART
     * cannot take (it is lost there, in overruns), so neither may this ring for long: a host
     * flooding the link above what the chip takes sees its excess dropped (from_host_dropped)
     * within 0.1-0.3 s instead of a backlog of seconds (64 KiB before) that delays every later
     * frame, heartbeats included; 8 KiB still absorbs a host's burst after a 100 ms stall at
     * 45 kB/s (2 KiB did not, on a loaded machine: heartbeats lost, a false trip). */
    ring_init(&from_host, 1u << 13);

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            on_xoff, NULL);
    spi_in = avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_INPUT);
    avr_register_io_write(avr, A_SPDR, on_spdr_write, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0), on_cs_adc, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 4), on_cs_enc, NULL);
    for (int i = 0; i < 3; i++) adc_irq[i] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + i);
    /* INT0 = PD0 (simavr 1.6's ATmega2560 core emulates INT0-INT3 only) */
    tach_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 0);

    proto_decoder_init(&host_decoder);
    open_pty(link);

    const double slot_s = 1.0 / rate;
    const avr_cycle_count_t slot_cycles = (avr_cycle_count_t)(avr->frequency / (uint32_t)rate);
    in_msg_t *inputs = calloc((size_t)lead + 1, sizeof(in_msg_t));
    out_msg_t out;
    int32_t last_tach = 0;
    int motor_on = 0;
    double t0 = wall_s();
    const double t_start = t0;
    double next_stats = stats_period;
    uint64_t late_batches = 0;
    double max_late = 0.0;
    /* Catching up after a late batch runs at most max_catch_up x real time: the device's
     * watchdog counts device time, and at a catch-up rate r a host gap of G wall seconds reaches
     * the firmware as r G device seconds (at the free-run rate of ~4.6x, the host's 50 ms
     * heartbeats arrived 230 ms apart and tripped the 200 ms watchdog of a healthy host). */
    const double min_batch_wall = (double)batch * slot_s / max_catch_up;
    double released = t0; /* wall time batch k started emulating */
    printf("{\"event\": \"ready\", \"sample_rate_hz\": %d, \"batch\": %d, \"lead\": %d}\n", rate,
           batch, lead);
    fflush(stdout);
    for (uint32_t k = 0; !stop_requested; k++) {
        if (reset_requested) { /* the RESET pin: the chip restarts, MCUSR says external */
            reset_requested = 0;
            avr_reset(avr);
            dev.len = 0; /* a frame the reset cut short never ends */
            avr_regbit_clear(avr, avr->reset_flags.porf);
            avr_regbit_set(avr, avr->reset_flags.extrf);
            printf("{\"event\": \"reset\", \"t_s\": %.6f, \"reason\": \"external\"}\n", sim_s());
            fflush(stdout);
        }
        in_msg_t *in = &inputs[k % (uint32_t)(lead + 1)];
        double w0 = wall_s();
        if (read_full(phys_fd, in, sizeof *in) < 0) break; /* physics side closed: done */
        physics_wait_s += wall_s() - w0;
        if (in->batch != k || in->n != (uint32_t)batch) {
            fprintf(stderr, "flapwing_simavr: physics batch %u (n %u), expected %u (n %d)\n",
                    in->batch, in->n, k, batch);
            return 1;
        }
        out.batch = k;
        out.n = (uint32_t)batch;
        for (int j = 0; j < batch; j++) {
            const in_slot_t *s = &in->slot[j];
            cur_x = s->load_x;
            cur_z = s->load_z;
            cur_flap = s->flap;
            int32_t mv[3] = {s->supply_mv * VDIV_DEN / VDIV_NUM, s->motor_mv * VDIV_DEN / VDIV_NUM,
                             s->current_ma};
            for (int i = 0; i < 3; i++) {
                int32_t v = mv[i] < 0 ? 0 : (mv[i] > 5000 ? 5000 : mv[i]);
                avr_raise_irq(adc_irq[i], (uint32_t)v);
            }
            int pulses = (int)((uint32_t)(s->tach_count - last_tach) & 0xFFFFu);
            last_tach = s->tach_count;
            avr_cycle_count_t end = avr->cycle + slot_cycles;
            for (int p = 0; p < pulses && p < 4; p++) {
                avr_raise_irq(tach_irq, 1);
                avr_cycle_count_t hi = avr->cycle + 160; /* 10 us pulse */
                while (avr->cycle < hi) avr_run(avr);
                avr_raise_irq(tach_irq, 0);
            }
            while (avr->cycle < end) {
                int st = avr_run(avr);
                if (st == cpu_Done || st == cpu_Crashed) {
                    fprintf(stderr, "flapwing_simavr: the firmware stopped (state %d) at %.6f s\n",
                            st, sim_s());
                    return 1;
                }
            }
            service_pty();
            (void)slot_s;
            /* What the firmware drives: OC3A duty (if the output is on) and the enable pin. */
            int en = (avr->data[A_PORTH] >> EN_PIN_H) & 1;
            int pwm_on = ((avr->data[A_TCCR3A] >> COM3A1_BIT) & 1) &&
                         ((avr->data[A_DDRE] >> PWM_PIN_E) & 1);
            uint32_t ocr = avr->data[A_OCR3AL] | ((uint32_t)avr->data[A_OCR3AL + 1] << 8);
            uint32_t top = avr->data[A_ICR3L] | ((uint32_t)avr->data[A_ICR3L + 1] << 8);
            int32_t duty = (en && pwm_on && top) ? (int32_t)((uint64_t)ocr * 1000000u / top) : 0;
            if (duty > 1000000) duty = 1000000;
            out.slot[j].duty_ppm = duty;
            last_duty_ppm = duty;
            out.slot[j].enabled = en;
            int on = duty > 0;
            if (on != motor_on) {
                motor_on = on;
                double t = sim_s();
                printf("{\"event\": \"%s\", \"t_s\": %.6f, \"duty\": %.6f, \"enabled\": %d, "
                       "\"last_host_byte_s\": %.6f, \"since_host_ms\": %.3f, "
                       "\"last_host_frame_s\": %.6f, \"since_host_frame_ms\": %.3f}\n",
                       on ? "motor_on" : "motor_off", t, duty * 1e-6, en, last_host_byte_s,
                       last_host_byte_s >= 0 ? (t - last_host_byte_s) * 1e3 : -1.0,
                       last_host_frame_s,
                       last_host_frame_s >= 0 ? (t - last_host_frame_s) * 1e3 : -1.0);
                fflush(stdout);
            }
        }
        if (write_full(phys_fd, &out, sizeof out) < 0) break;
        if (sim_s() >= next_stats) {
            next_stats += stats_period;
            print_stats(diag);
        }
        /* Real time: hold batch k's end to the wall clock (absolute schedule). */
        double due = t0 + (double)(k + 1) * batch * slot_s;
        double now = wall_s();
        if (!realtime) {
            /* --free-run (benchmarks): as fast as the host allows */
        } else if (now < due) {
            sleep_s(due - now);
        } else {
            if (now - due > 0.004) {
                late_batches++;
                if (now - due > max_late) max_late = now - due;
            }
            if (now - due > 1.0) { /* far behind (suspended?): re-anchor, say so */
                printf("{\"event\": \"late\", \"t_s\": %.6f, \"late_s\": %.3f}\n", sim_s(), now - due);
                fflush(stdout);
                t0 += now - due;
            } else if (now < released + min_batch_wall) {
                sleep_s(released + min_batch_wall - now); /* catching up, at a bounded rate */
            }
        }
        released = wall_s();
    }
    print_stats(diag);
    printf("{\"event\": \"exit\", \"t_s\": %.6f, \"wall_s\": %.6f, \"late_batches\": %llu, "
           "\"max_late_s\": %.4f}\n",
           sim_s(), wall_s() - t_start, (unsigned long long)late_batches, max_late);
    fflush(stdout);
    if (link && *link) { /* remove the link only if it is still ours */
        char target[256];
        ssize_t n = readlink(link, target, sizeof target - 1);
        if (n > 0) {
            target[n] = 0;
            if (strcmp(target, pty_name) == 0) unlink(link);
        }
    }
    return 0;
}
