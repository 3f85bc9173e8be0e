/*
 * flapwing rig firmware: protocol v1 device side (docs/rig-protocol.md) for the ATmega2560.
 *
 * Structure: interrupt handlers only move bytes and time stamps (UART RX/TX rings, Timer1
 * sample tick, tachometer edge, ADC channel chain); everything else runs once per sample tick
 * in the main loop, which sleeps (idle mode) between ticks. Real time is Timer1's tick count:
 * the device clock (device_time_us) and the device watchdog are counted in the Timer1
 * interrupt, which also stops the motor when the watchdog expires, so neither depends on the
 * main loop keeping up. A main loop that falls behind processes the newest tick and counts the
 * ticks it skipped (fw_diag.ticks_missed), it never replays a backlog.
 *
 * Host input is bounded per tick (issue 31): the UART interrupt takes at most RX_ISR_BUDGET
 * bytes a tick (then it masks itself until the next tick; the UART drops what arrives
 * meanwhile, counted as overruns), forwards to the ring only the bytes that can belong to a
 * frame (from each sync pair, one maximal frame's worth: random garbage costs the interrupt
 * and nothing else), and the main loop decodes at most RX_DECODE_BUDGET bytes a tick.
 *
 * Per tick: read the load ADC (ADS131M02 frame over SPI) and the flap encoder (AS5048A), take
 * the latest supply/motor-voltage/current conversions, execute host commands, run the device
 * watchdog, ramps, the motor control (VOLTAGE open loop against the measured supply, FREQUENCY
 * PI on the tachometer), stall/over-force trips and tare, then queue one SAMPLE frame.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <string.h>

#include "board.h"
#include "config.h"
#include "proto.h"

/* ------------------------------------------------------------------ UART rings */
_Static_assert((RX_RING_SIZE & (RX_RING_SIZE - 1u)) == 0 && RX_RING_SIZE <= 256u,
               "RX_RING_SIZE: a power of 2, at most 256 (uint8_t indices)");
_Static_assert((TX_RING_SIZE & (TX_RING_SIZE - 1u)) == 0 && TX_RING_SIZE <= 256u,
               "TX_RING_SIZE: a power of 2, at most 256 (uint8_t indices)");
_Static_assert(RX_DECODE_BUDGET <= RX_RING_SIZE, "the ring holds one tick's budget");
static volatile uint8_t rx_ring[RX_RING_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t uart_break;
static volatile uint8_t rx_budget = RX_ISR_BUDGET; /* UART bytes still taken this tick */
static volatile uint8_t rx_forward;  /* bytes still forwarded after the last sync pair */
static volatile uint8_t rx_prev;     /* the previous byte (sync pairs across calls) */
/* ISR-side counters, 16 bit (folded into fw_diag's 32-bit totals every tick) */
static volatile uint16_t rx_taken;     /* bytes the interrupt took (budget used, Timer1) */
static volatile uint16_t rx_ring_full; /* bytes lost on a full ring */
static volatile uint16_t rx_overruns;  /* UART data overruns (DOR): bytes lost while masked */
static volatile uint16_t rx_throttled; /* ticks in which the budget masked the interrupt */
static volatile uint16_t rx_sync_starts; /* candidates opened (their first sync byte pushed) */
static volatile uint8_t tx_ring[TX_RING_SIZE];
static volatile uint8_t tx_head, tx_tail;

/* The UART interrupts run 36 (TX) and up to RX_ISR_BUDGET (RX) times a tick: written in
 * assembly (naked, only the registers they use saved), which took the compiled versions' cost
 * of about 85-90 cycles each to about 45 (TX) and 60 (RX, garbage byte); firmware/README.md,
 * CPU budget. C equivalents in the comments.
 *
 * RX, per byte:
 *   status = UCSR0A; b = UDR0;
 *   if (status & DOR0) rx_overruns++;
 *   if ((status & FE0) && b == 0) { uart_break = 1; return; }      UART break: link lost
 *   if (rx_prev == 0xA5 && b == 0x5A) { if (!rx_forward) push(0xA5); rx_forward = MAX - 1; }
 *   rx_prev = b;
 *   if (rx_forward) { rx_forward--; push(b); }                     else: filtered, not decoded
 *   rx_budget -= forwarded ? 2 : 1;                 a forwarded byte is decoded too
 *   if (rx_budget <= 0) { rx_budget = 0; UCSR0B &= ~RXCIE0; }       until the next tick
 * Forwarding from each sync pair one maximal frame (PROTO_MAX_FRAME bytes from its first sync
 * byte) hands every candidate the decoder would examine to it whole, with the byte after it,
 * so the decoder takes the same decisions as on the unfiltered stream (every sync pair is
 * forwarded, so a resync inside a rejected candidate is found too). push(): into rx_ring, or,
 * when it is full, rx_ring_full++ and nothing more of this candidate is forwarded (the decoder
 * gets whole frames or one cut one, not a frame with holes in every few bytes). */
ISR(UART_RX_VECT, ISR_NAKED) {
    __asm__ volatile(
        "push r23\n\t"
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r25\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r24, %[ucsra]\n\t"
        "lds r25, %[udr]\n\t"
        "andi r24, %[errmask]\n\t"
        "breq 1f\n\t"
        "sbrs r24, %[dor]\n\t"
        "rjmp 6f\n\t"
        "lds r30, %[ovr]\n\t"
        "lds r31, %[ovr]+1\n\t"
        "adiw r30, 1\n\t"
        "sts %[ovr]+1, r31\n\t"
        "sts %[ovr], r30\n\t"
        "6:\n\t"
        "sbrs r24, %[fe]\n\t"
        "rjmp 1f\n\t"
        "tst r25\n\t"
        "brne 1f\n\t"
        "ldi r24, 1\n\t"
        "sts %[brk], r24\n\t"
        "rjmp 9f\n\t"
        "1:\n\t" /* sync pair? */
        "lds r24, %[prev]\n\t"
        "sts %[prev], r25\n\t"
        "cpi r24, %[s0]\n\t"
        "brne 2f\n\t"
        "cpi r25, %[s1]\n\t"
        "brne 2f\n\t"
        "lds r24, %[fwd]\n\t"
        "tst r24\n\t"
        "brne 3f\n\t"
        "ldi r24, %[s0]\n\t"
        "rcall 10f\n\t"
        "lds r30, %[starts]\n\t"
        "lds r31, %[starts]+1\n\t"
        "adiw r30, 1\n\t"
        "sts %[starts]+1, r31\n\t"
        "sts %[starts], r30\n\t"
        "3:\n\t"
        "ldi r24, %[maxf]\n\t"
        "rjmp 4f\n\t"
        "2:\n\t" /* forwarding? */
        "lds r24, %[fwd]\n\t"
        "tst r24\n\t"
        "breq 8f\n\t"
        "4:\n\t"
        "dec r24\n\t"
        "sts %[fwd], r24\n\t"
        "mov r24, r25\n\t"
        "rcall 10f\n\t"
        "ldi r23, 2\n\t" /* a forwarded byte costs 2 of the budget (it is decoded too) */
        "rjmp 7f\n\t"
        "8:\n\t"
        "ldi r23, 1\n\t"
        "7:\n\t" /* budget */
        "lds r24, %[budget]\n\t"
        "sub r24, r23\n\t"
        "breq 5f\n\t"
        "brcc 12f\n\t"
        "5:\n\t" /* used up: masked until the next tick */
        "clr r24\n\t"
        "sts %[budget], r24\n\t"
        "lds r24, %[ucsrb]\n\t"
        "andi r24, %[norxcie]\n\t"
        "sts %[ucsrb], r24\n\t"
        "rjmp 9f\n\t"
        "12:\n\t"
        "sts %[budget], r24\n\t"
        "9:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r25\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "pop r23\n\t"
        "reti\n\t"
        "10:\n\t" /* push(r24); clobbers r23, r30, r31 */
        "lds r30, %[head]\n\t"
        "mov r23, r30\n\t"
        "inc r23\n\t"
        "andi r23, %[mask]\n\t"
        "lds r31, %[tail]\n\t"
        "cp r23, r31\n\t"
        "breq 11f\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(%[ring]))\n\t"
        "sbci r31, hi8(-(%[ring]))\n\t"
        "st Z, r24\n\t"
        "sts %[head], r23\n\t"
        "ret\n\t"
        "11:\n\t" /* full: count it, and forward nothing more of this candidate */
        "clr r30\n\t"
        "sts %[fwd], r30\n\t"
        "lds r30, %[full]\n\t"
        "lds r31, %[full]+1\n\t"
        "adiw r30, 1\n\t"
        "sts %[full]+1, r31\n\t"
        "sts %[full], r30\n\t"
        "ret\n\t"
        :
        : [ucsra] "n"(_SFR_MEM_ADDR(UCSR0A)), [udr] "n"(_SFR_MEM_ADDR(UDR0)),
          [ucsrb] "n"(_SFR_MEM_ADDR(UCSR0B)), [errmask] "M"(_BV(FE0) | _BV(DOR0)),
          [dor] "I"(DOR0), [fe] "I"(FE0), [ovr] "i"(&rx_overruns), [brk] "i"(&uart_break),
          [prev] "i"(&rx_prev), [s0] "M"(PROTO_SYNC0), [s1] "M"(PROTO_SYNC1),
          [fwd] "i"(&rx_forward), [maxf] "M"(PROTO_MAX_FRAME - 1u), [budget] "i"(&rx_budget),
          [norxcie] "n"(0xFFu & ~_BV(RXCIE0)), [head] "i"(&rx_head), [tail] "i"(&rx_tail),
          [mask] "M"(RX_RING_SIZE - 1u), [ring] "i"(rx_ring), [full] "i"(&rx_ring_full),
          [starts] "i"(&rx_sync_starts));
}

/* TX, per byte: if (tx_tail == tx_head) UCSR0B &= ~UDRIE0; else UDR0 = tx_ring[tx_tail++];
 * (a 256-byte ring: the uint8_t index wraps by itself). */
_Static_assert(TX_RING_SIZE == 256u, "the TX interrupt's index wraps at 256");
ISR(UART_UDRE_VECT, ISR_NAKED) {
    __asm__ volatile(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r30, %[tail]\n\t"
        "lds r24, %[head]\n\t"
        "cp r30, r24\n\t"
        "breq 1f\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(%[ring]))\n\t"
        "sbci r31, hi8(-(%[ring]))\n\t"
        "ld r24, Z\n\t"
        "sts %[udr], r24\n\t"
        "lds r24, %[tail]\n\t"
        "inc r24\n\t"
        "sts %[tail], r24\n\t"
        "rjmp 2f\n\t"
        "1:\n\t"
        "lds r24, %[ucsrb]\n\t"
        "andi r24, %[noudrie]\n\t"
        "sts %[ucsrb], r24\n\t"
        "2:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti\n\t"
        :
        : [tail] "i"(&tx_tail), [head] "i"(&tx_head), [ring] "i"(tx_ring),
          [udr] "n"(_SFR_MEM_ADDR(UDR0)), [ucsrb] "n"(_SFR_MEM_ADDR(UCSR0B)),
          [noudrie] "n"(0xFFu & ~_BV(UDRIE0)));
}

static uint8_t tx_free(void) {
    return (uint8_t)((tx_tail - tx_head - 1u) & (TX_RING_SIZE - 1u)); /* 8-bit reads: atomic */
}

/* ------------------------------------------------------------------ device state */
/* Diagnostics in RAM at a symbol (fw_diag) a debugger or the simavr harness can read. */
typedef struct {
    proto_rx_stats_t rx;     /* host-frame decoder counters (bytes the decoder saw) */
    uint32_t frames_dropped; /* device frames dropped on a full transmit ring */
    uint32_t encoder_errors; /* flap encoder replies with bad parity or the error flag */
    uint32_t rx_overflows;   /* host bytes lost on a full receive ring */
    uint32_t ticks;          /* sample ticks processed */
    /* issue 31 (appended: the harness reads fields by offset) */
    uint32_t ticks_missed;   /* ticks the main loop skipped because it was late */
    uint32_t rx_filtered;    /* host bytes outside any candidate frame (not decoded) */
    uint32_t rx_overruns;    /* UART overruns while the RX budget masked the interrupt */
    uint32_t rx_throttled;   /* ticks in which the RX budget was used up */
    uint32_t adc_overruns;   /* ticks whose ADC chain had not finished (values kept) */
    uint32_t watchdog_trips; /* device watchdog stops (Timer1 interrupt) */
    uint32_t reset_flags;    /* MCUSR at start-up (bit 0 PORF, 1 EXTRF, 2 BORF, 3 WDRF) */
    uint32_t tick_cycles_max; /* longest tick() [CPU cycles, Timer1 resolution 8], interrupts in */
    uint32_t tick_cycles_avg; /* mean of the last 16 ticks [CPU cycles] */
} fw_diag_t;
volatile fw_diag_t fw_diag;

static uint16_t tx_seq;
static uint8_t reset_reason; /* MCUSR at start-up, reported in HELLO (protocol v2) */
static uint8_t tx_overrun;     /* a frame was dropped since the last SAMPLE sent */
static uint32_t frames_dropped;
static uint8_t streaming;      /* SAMPLE frames flow after the first valid host frame */
static proto_decoder_t decoder;

/* Queue a whole frame or drop it whole (protocol 5.7); the sequence number is used either way. */
static void send_frame(const uint8_t *frame, uint8_t n) {
    tx_seq++;
    if (tx_free() < n) {
        tx_overrun = 1;
        frames_dropped++;
        return;
    }
    uint8_t head = tx_head;
    for (uint8_t i = 0; i < n; i++) {
        tx_ring[head] = frame[i];
        head = (uint8_t)((head + 1u) & (TX_RING_SIZE - 1u));
    }
    uint8_t sreg = SREG;
    cli();
    tx_head = head;
    UCSR0B |= _BV(UDRIE0);
    SREG = sreg;
}

static uint8_t frame_buf[PROTO_MAX_FRAME];

static void send_hello(void) {
    proto_hello_t h;
    memset(&h, 0, sizeof h);
    h.firmware[0] = FW_VERSION_MAJOR;
    h.firmware[1] = FW_VERSION_MINOR;
    h.firmware[2] = FW_VERSION_PATCH;
    h.device_id = FW_DEVICE_ID;
    h.sample_rate_hz = SAMPLE_RATE_HZ;
    h.watchdog_ms = WATCHDOG_MS;
    h.load_full_scale_counts = LOAD_FULL_SCALE_COUNTS;
    h.tach_pulses_per_rev = TACH_PULSES_PER_REV;
    h.capabilities = CAP_DEVICE_TARE | CAP_FREQUENCY_MODE | CAP_WATCHDOG | CAP_CURRENT_SENSE;
    memcpy(h.model, FW_MODEL, sizeof FW_MODEL - 1);
    h.reset_reason = reset_reason;
    send_frame(frame_buf, proto_encode_hello(frame_buf, tx_seq, &h));
}

static void send_ack(const proto_command_t *c) {
    send_frame(frame_buf, proto_encode_ack(frame_buf, tx_seq, c->type, c->seq));
}

static void send_nack(const proto_command_t *c, uint8_t reason) {
    send_frame(frame_buf, proto_encode_nack(frame_buf, tx_seq, c->type, c->seq, reason));
}

/* ------------------------------------------------------------------ time base (Timer1) */
static volatile uint32_t tick_count;   /* sample ticks since start (ISR): real time */
static volatile uint8_t tick_pending;  /* set with each tick, cleared by the main loop */
static uint32_t ticks_done;            /* the tick the main loop processed last */
static uint32_t ticks_processed, ticks_missed;

/* Device watchdog (protocol 5.1) on real time: wd_alive_tick is the tick of the last frame that
 * feeds it; wd_armed while the motor may run. The Timer1 interrupt stops the motor itself when
 * it expires (driver disabled, PWM 0) and tells the main loop (wd_fired), so a main loop slowed
 * down by any input cannot delay the stop. */
#define WATCHDOG_TICKS ((uint32_t)WATCHDOG_MS * SAMPLE_RATE_HZ / 1000u)
static volatile uint32_t wd_alive_tick;
static volatile uint8_t wd_armed, wd_fired;

static inline void pwm_off_now(void) {
#if defined(__AVR_ATmega2560__)
    OCR3A = 0;
#else
    OCR2B = 0;
#endif
    DRV_EN_PORT &= (uint8_t)~_BV(DRV_EN_BIT);
}

ISR(TIMER1_COMPA_vect) {
    uint32_t t = tick_count + 1u;
    tick_count = t;
    tick_pending = 1;
    if (wd_armed && (uint32_t)(t - wd_alive_tick) > WATCHDOG_TICKS) {
        pwm_off_now();
        wd_armed = 0;
        wd_fired = 1;
    }
    /* a new tick's RX budget */
    if (!(UCSR0B & _BV(RXCIE0))) rx_throttled++;
    rx_taken += (uint8_t)(RX_ISR_BUDGET - rx_budget);
    rx_budget = RX_ISR_BUDGET;
    UCSR0B |= _BV(RXCIE0);
}


/* Device time [us] from the tick counter and Timer1; call with interrupts disabled. */
static uint32_t now_us_locked(void) {
    uint16_t tcnt = TCNT1;
    uint32_t ticks = tick_count;
    if ((TIFR1 & _BV(OCF1A)) && tcnt < (TIMER1_TOP / 2)) ticks++; /* compare match pending */
    return ticks * TICK_US + tcnt / TIMER1_TICKS_PER_US;
}

/* ------------------------------------------------------------------ tachometer (INT) */
static volatile uint16_t tach_count;
static volatile uint32_t tach_last_us, tach_prev_us;
static volatile uint8_t tach_pulses; /* saturates at 2: a period needs two pulses */

ISR(TACH_VECT) {
    uint32_t t = now_us_locked();
    tach_prev_us = tach_last_us;
    tach_last_us = t;
    tach_count++;
    if (tach_pulses < 2) tach_pulses++;
}

/* ------------------------------------------------------------------ analog (AVR ADC chain) */
static const uint8_t adc_channels[3] = {ADC_CH_SUPPLY, ADC_CH_MOTOR_V, ADC_CH_CURRENT};
static volatile uint16_t adc_value[3];
static volatile uint8_t adc_index = 3;

static void adc_start(uint8_t i) {
    ADMUX = (uint8_t)(_BV(REFS0) | (adc_channels[i] & 0x07)); /* AVcc reference */
    ADCSRA |= _BV(ADSC);
}

/* The chain: conversion i of channel adc_channels[i] lands in adc_value[i]; adc_index = 3 when
 * the chain is done. The main loop starts a chain only when the previous one is done (never
 * mid-conversion: a restart changed ADMUX under a running conversion and could put one
 * channel's result in another's slot, issue 31). */
ISR(ADC_vect) {
    uint8_t i = adc_index;
    adc_value[i] = ADC;
    adc_index = ++i;
    if (i < 3) adc_start(i);
}
static uint32_t adc_overruns;

/* Pin voltage [mV] x scale, in fixed point: (raw * VREF * scale) >> 10 (no division). */
static int32_t adc_scaled(uint8_t i, int32_t vref_times_scale) {
    uint16_t raw;
    uint8_t sreg = SREG;
    cli();
    raw = adc_value[i];
    SREG = sreg;
    return ((int32_t)raw * vref_times_scale + 512) >> 10;
}

/* ------------------------------------------------------------------ SPI sensors */
static uint8_t spi_xfer(uint8_t out) {
    SPDR = out;
    while (!(SPSR & _BV(SPIF))) {
    }
    return SPDR;
}

/* ADS131M02 data frame (24-bit words): STATUS, CH0, CH1, CRC; the host word is NULL (0). */
static void read_load_adc(int32_t *x, int32_t *z) {
    uint8_t w[12];
    SPI_PORT &= (uint8_t)~_BV(CS_ADC_BIT);
    for (uint8_t i = 0; i < 12; i++) w[i] = spi_xfer(0);
    SPI_PORT |= _BV(CS_ADC_BIT);
    int32_t a = ((int32_t)w[3] << 16) | ((int32_t)w[4] << 8) | w[5];
    int32_t b = ((int32_t)w[6] << 16) | ((int32_t)w[7] << 8) | w[8];
    if (a & 0x800000L) a -= 0x1000000L; /* sign-extend 24 -> 32 bits */
    if (b & 0x800000L) b -= 0x1000000L;
    *x = a;
    *z = b;
}

static uint32_t encoder_errors;

/* AS5048A: command 0xFFFF (read angle); 16-bit reply: even parity (bit 15), error flag (bit 14),
 * 14-bit angle. A reply with bad parity or the error flag keeps the previous angle. */
static int16_t read_flap(void) {
    static int16_t last;
    SPI_PORT &= (uint8_t)~_BV(CS_ENC_BIT);
    uint16_t v = (uint16_t)((uint16_t)spi_xfer(0xFF) << 8);
    v |= spi_xfer(0xFF);
    SPI_PORT |= _BV(CS_ENC_BIT);
    uint8_t parity = 0;
    for (uint16_t m = v; m; m >>= 1) parity ^= (uint8_t)(m & 1u);
    if (parity || (v & 0x4000u)) {
        encoder_errors++;
        return last;
    }
    int16_t angle = (int16_t)(v & 0x3FFFu);
    if (angle >= 8192) angle = (int16_t)(angle - 16384); /* signed around the zero position */
    last = angle;
    return angle;
}

/* ------------------------------------------------------------------ motor */
static uint8_t mode = MODE_STOP;
static uint8_t enabled;
static float target;        /* commanded value [V or Hz] */
static float setpoint;      /* ramped set-point [V or Hz] */
static float ramp_per_step; /* [V or Hz per control step] */
static float integral_v;    /* frequency loop integrator [V] */
static float applied_v;     /* voltage the driver is asked to apply [V] */
static uint16_t latched;    /* latched status bits */
static uint32_t expect_since_tick;
static float expected_hz; /* speed the nominal motor would have reached (first-order lag) */

static void pwm_init(void) {
#if defined(__AVR_ATmega2560__)
    TCCR3A = _BV(COM3A1) | _BV(WGM31); /* fast PWM, TOP = ICR3, non-inverting OC3A */
    TCCR3B = _BV(WGM33) | _BV(WGM32) | _BV(CS30);
    ICR3 = PWM_TOP;
    OCR3A = 0;
#else
    TCCR2A = _BV(COM2B1) | _BV(WGM21) | _BV(WGM20); /* fast PWM, TOP = OCR2A, OC2B */
    TCCR2B = _BV(WGM22) | _BV(CS21);                /* /8: 2 MHz, TOP 99 -> 20 kHz */
    OCR2A = (uint8_t)(F_CPU / 8UL / PWM_HZ - 1UL);
    OCR2B = 0;
#endif
    PWM_DDR |= _BV(PWM_BIT);
}

static void pwm_set(float duty) {
    if (duty < 0.0f) duty = 0.0f;
    if (duty > 1.0f) duty = 1.0f;
#if defined(__AVR_ATmega2560__)
    uint16_t ocr = (uint16_t)(duty * (float)PWM_TOP + 0.5f);
#else
    uint8_t ocr = (uint8_t)(duty * (float)(F_CPU / 8UL / PWM_HZ - 1UL) + 0.5f);
#endif
    uint8_t sreg = SREG;
    cli(); /* the watchdog interrupt writes it too (16-bit register: one writer at a time) */
    if (!wd_armed) ocr = 0; /* the watchdog stopped the motor: nothing may drive it again */
#if defined(__AVR_ATmega2560__)
    OCR3A = ocr;
#else
    OCR2B = ocr;
#endif
    SREG = sreg;
}

static void driver_enable(uint8_t on) {
    if (on) {
        DRV_EN_PORT |= _BV(DRV_EN_BIT);
    } else {
        DRV_EN_PORT &= (uint8_t)~_BV(DRV_EN_BIT);
    }
}

/* Stop the motor at once: driver disabled, PWM 0, set-points zeroed; latch the reason. */
static void motor_stop(uint16_t latch) {
    uint8_t sreg = SREG;
    cli();
    wd_armed = 0;
    pwm_off_now();
    SREG = sreg;
    enabled = 0;
    mode = MODE_STOP;
    target = setpoint = integral_v = applied_v = expected_hz = 0.0f;
    latched |= latch;
}

/* The soft-float division costs ~500 cycles; the period changes at most once per tach pulse
 * (or while it grows after the last one), so the last result is kept. */
static float measured_frequency_hz(uint32_t period_us) {
    static uint32_t last_period;
    static float last_hz;
    if (period_us == 0) return 0.0f;
    if (period_us != last_period) {
        last_period = period_us;
        last_hz = 1.0e6f / ((float)period_us * (float)TACH_PULSES_PER_REV);
    }
    return last_hz;
}

/* ------------------------------------------------------------------ tare */
static uint16_t tare_left, tare_n;
static int64_t tare_sum[2];
static int32_t tare_offset[2];
static uint8_t tared;

/* ------------------------------------------------------------------ commands */
static uint8_t finite_f(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return ((u >> 23) & 0xFFu) != 0xFFu;
}

/* The tick of the last frame that feeds the watchdog: accepted MOTOR commands and HEARTBEAT. */
static void feed_watchdog(void) {
    uint8_t sreg = SREG;
    cli();
    wd_alive_tick = tick_count;
    SREG = sreg;
}

/* After any (re)start, a run command is refused (NACK FAULT) until a STOP has arrived: a host
 * that has not yet seen this start's HELLO may still be sending the set-point of before the
 * reset (or re-sending it, unacknowledged), and the motor must not start from that (hosts send
 * STOP when they connect; the rig node does). */
static uint8_t stop_seen;

/* Every MOTOR and TARE is answered (protocol 5.4): STOP acts whatever its other fields hold;
 * then an unknown mode is NACK BAD_MODE, a NaN/inf value or ramp NACK BAD_VALUE, a value or
 * ramp outside the limits NACK OUT_OF_RANGE, all without touching the motor or feeding the
 * watchdog (a host stuck re-sending a refused command must not keep a running motor alive). */
static void execute(const proto_command_t *c, void *ctx) {
    (void)ctx;
    uint32_t now = ticks_done;
    streaming = 1;
    switch (c->type) {
    case FT_GET_VERSION:
        send_hello();
        break;
    case FT_HEARTBEAT:
        feed_watchdog();
        break;
    case FT_TARE:
        if (c->samples == 0) {
            send_nack(c, NACK_OUT_OF_RANGE);
        } else if (tare_left) {
            send_nack(c, NACK_BUSY);
        } else {
            tare_left = tare_n = c->samples;
            tare_sum[0] = tare_sum[1] = 0;
            send_ack(c);
        }
        break;
    case FT_MOTOR: {
        if (c->mode == MODE_STOP) {
            motor_stop(0);
            feed_watchdog();
            stop_seen = 1;
            send_ack(c);
            break;
        }
        if (c->mode != MODE_VOLTAGE && c->mode != MODE_FREQUENCY) {
            send_nack(c, NACK_BAD_MODE);
            break;
        }
        if (!finite_f(c->value) || !finite_f(c->ramp_rate)) {
            send_nack(c, NACK_BAD_VALUE);
            break;
        }
        float vmax = c->mode == MODE_VOLTAGE ? LIMIT_VOLTAGE_V : LIMIT_FREQUENCY_HZ;
        float rmax = c->mode == MODE_VOLTAGE ? LIMIT_RAMP_V_PER_S : LIMIT_RAMP_HZ_PER_S;
        if (!(c->value >= 0.0f && c->value <= vmax && c->ramp_rate > 0.0f && c->ramp_rate <= rmax)) {
            send_nack(c, NACK_OUT_OF_RANGE);
            break;
        }
        if (!stop_seen) {
            send_nack(c, NACK_FAULT);
            break;
        }
        feed_watchdog();
        if (!enabled) {
            expect_since_tick = now;
            setpoint = 0.0f;
            integral_v = 0.0f;
        } else if (mode != c->mode) {
            /* switch modes bumplessly: continue from the present operating point */
            if (c->mode == MODE_FREQUENCY) {
                float f = MOTOR_HZ_PER_V * (applied_v - MOTOR_DEADBAND_V);
                setpoint = f > 0.0f ? f : 0.0f;
                integral_v = 0.0f;
            } else {
                setpoint = applied_v;
            }
        }
        latched = 0; /* latches clear on a new MOTOR command other than STOP */
        mode = c->mode;
        target = c->value;
        ramp_per_step = c->ramp_rate * (1.0f / (float)CONTROL_HZ);
        enabled = 1;
        cli();
        wd_armed = 1;
        wd_fired = 0;
        sei();
        driver_enable(1);
        send_ack(c);
        break;
    }
    default:
        break;
    }
}

/* ------------------------------------------------------------------ one sample tick */
static void tick(void) {
    uint32_t now_tick = ticks_done;
    if (wd_fired) { /* the Timer1 interrupt already stopped the driver: the bookkeeping */
        wd_fired = 0;
        fw_diag.watchdog_trips++;
        if (enabled) motor_stop(ST_WATCHDOG_TRIPPED);
    }
    /* Sampling instant and sensors first, so their timing does not depend on the commands. */
    uint32_t t_us, last_us, prev_us;
    uint16_t tcount;
    uint8_t pulses;
    cli();
    t_us = now_us_locked();
    last_us = tach_last_us;
    prev_us = tach_prev_us;
    tcount = tach_count;
    pulses = tach_pulses;
    sei();
    int32_t raw[2];
    read_load_adc(&raw[0], &raw[1]);
    int16_t flap = read_flap();
    int32_t supply_mv = adc_scaled(0, ADC_VREF_MV * VDIV_NUM / VDIV_DEN);
    int32_t motor_mv = adc_scaled(1, ADC_VREF_MV * VDIV_NUM / VDIV_DEN);
    int32_t current_ma = adc_scaled(2, ADC_VREF_MV * CURRENT_MA_PER_MV);
    if (adc_index >= 3) { /* conversions for the next tick, once the last chain is done */
        adc_index = 0;
        adc_start(0);
    } else {
        adc_overruns++; /* still converting: leave it, its values land next tick */
    }

    /* Host bytes: at most RX_DECODE_BUDGET a tick, and no more once RX_DECODE_CHECKS candidate
     * frames were checked (CRC, maybe a command executed): the rest waits in the ring, which the
     * interrupt's budget keeps from growing without end; the decoder never blocks. */
    uint8_t checks = 0;
    for (uint8_t n = RX_DECODE_BUDGET; n && rx_tail != rx_head; n--) {
        uint8_t tail = rx_tail;
        uint8_t b = rx_ring[tail];
        rx_tail = (uint8_t)((tail + 1u) & (RX_RING_SIZE - 1u));
        checks = (uint8_t)(checks + proto_decoder_feed(&decoder, b, execute, 0));
        if (checks >= RX_DECODE_CHECKS) break;
    }
    if (uart_break) { /* link loss (protocol 5.2): stop at once, HELLO when it comes back */
        uart_break = 0;
        if (enabled) motor_stop(ST_WATCHDOG_TRIPPED);
        streaming = 0;
        send_hello();
    }

    /* Tachometer period: at least the time since the last pulse; 0 after the timeout. */
    uint32_t since = t_us - last_us;
    uint32_t period = 0;
    if (pulses >= 2 && since < TACH_TIMEOUT_US) {
        period = last_us - prev_us;
        if (since > period) period = since;
    }

    /* Device watchdog (protocol 5.1): counted and enforced in the Timer1 interrupt. */

    static uint8_t ramping;
    static uint32_t control_tick;
    if (!enabled) ramping = 0;
    if (enabled && (uint32_t)(now_tick - control_tick) >= CONTROL_DIV) {
        control_tick = now_tick;
        if (setpoint < target) {
            setpoint += ramp_per_step;
            if (setpoint > target) setpoint = target;
        } else if (setpoint > target) {
            setpoint -= ramp_per_step;
            if (setpoint < target) setpoint = target;
        }
        ramping = setpoint != target;
        float v;
        if (mode == MODE_VOLTAGE) {
            v = setpoint;
        } else { /* FREQUENCY: feed-forward from the nominal motor map + PI on the tachometer */
            float ff = setpoint > 0.0f ? MOTOR_DEADBAND_V + setpoint * (1.0f / MOTOR_HZ_PER_V)
                                       : 0.0f;
            /* Feedback only once the tachometer measures a period (two pulses): before that
             * the error is meaningless and integrating it would wind the voltage up. */
            float err = period ? setpoint - measured_frequency_hz(period) : 0.0f;
            if (setpoint > 0.0f) {
                integral_v += FREQ_KI_V_PER_HZ_S * (1.0f / (float)CONTROL_HZ) * err;
                if (integral_v > FREQ_I_LIMIT_V) integral_v = FREQ_I_LIMIT_V;
                if (integral_v < -FREQ_I_LIMIT_V) integral_v = -FREQ_I_LIMIT_V;
            } else {
                integral_v = 0.0f;
            }
            v = setpoint > 0.0f ? ff + FREQ_KP_V_PER_HZ * err + integral_v : 0.0f;
            if (v < 0.0f) v = 0.0f;
            if (v > LIMIT_VOLTAGE_V) v = LIMIT_VOLTAGE_V;
        }
        applied_v = v;
        /* Open loop against the measured supply: duty = V / V_supply. */
        float vs = (float)supply_mv * 1.0e-3f;
        pwm_set(vs > 1.0f ? v / vs : 0.0f);

        /* Stall (protocol 5.5): pulses expected at the speed the nominal motor would have
         * reached by now (its steady speed at this voltage through the first-order lag), but
         * none for stall_detect_s + 2 tau + 2 expected pulse periods. */
        float f_ss = MOTOR_HZ_PER_V * (v - MOTOR_DEADBAND_V);
        expected_hz += ((f_ss > 0.0f ? f_ss : 0.0f) - expected_hz) *
                       (1.0f / (MOTOR_TAU_S * (float)CONTROL_HZ));
        float f_exp = expected_hz * (float)TACH_PULSES_PER_REV;
        if (f_exp < 0.3f) {
            expect_since_tick = now_tick;
        } else {
            uint32_t ref_us = expect_since_tick * TICK_US;
            if (pulses && (last_us - ref_us) < 0x80000000UL) ref_us = last_us; /* later of both */
            /* (t - ref) > STALL_DETECT_S + 2 tau + 2 / f_exp, without a division */
            float waited_s = (float)(t_us - ref_us) * 1.0e-6f;
            if ((waited_s - STALL_DETECT_S - 2.0f * MOTOR_TAU_S) * f_exp > 2.0f) motor_stop(ST_STALL);
        }
    }

    /* Load channels: saturation, tare, over-force. */
    uint16_t status = latched;
    if (raw[0] >= (int32_t)LOAD_FULL_SCALE_COUNTS || raw[0] <= -(int32_t)LOAD_FULL_SCALE_COUNTS)
        status |= ST_SATURATION_X;
    if (raw[1] >= (int32_t)LOAD_FULL_SCALE_COUNTS || raw[1] <= -(int32_t)LOAD_FULL_SCALE_COUNTS)
        status |= ST_SATURATION_Z;
    if (tare_left) {
        tare_sum[0] += raw[0];
        tare_sum[1] += raw[1];
        if (--tare_left == 0) {
            for (uint8_t i = 0; i < 2; i++) {
                int64_t s = tare_sum[i];
                int64_t half = (int64_t)(tare_n / 2);
                tare_offset[i] = (int32_t)((s >= 0 ? s + half : s - half) / (int64_t)tare_n);
            }
            tared = 1;
        }
    }
    int32_t rep[2] = {raw[0] - tare_offset[0], raw[1] - tare_offset[1]};
    if (enabled && (rep[0] > OVER_FORCE_COUNTS || rep[0] < -OVER_FORCE_COUNTS ||
                    rep[1] > OVER_FORCE_COUNTS || rep[1] < -OVER_FORCE_COUNTS)) {
        motor_stop(ST_OVER_FORCE);
    }
    status |= latched;
    if (enabled) status |= ST_MOTOR_ENABLED;
    if (ramping && enabled) status |= ST_RAMPING;
    if (tare_left) status |= ST_TARE_ACTIVE;
    if (tared) status |= ST_TARED;
    if (tx_overrun) status |= ST_TX_OVERRUN;

    if (streaming) {
        proto_sample_t s;
        s.device_time_us = now_tick * TICK_US; /* the sampling instant of this tick */
        s.load_x_counts = rep[0];
        s.load_z_counts = rep[1];
        s.flap_counts = flap;
        s.tach_count = tcount;
        s.tach_period_us = period;
        s.motor_voltage_mv = (int16_t)(motor_mv > 32767 ? 32767 : motor_mv);
        s.motor_current_ma = (int16_t)(current_ma > 32767 ? 32767 : current_ma);
        s.status = status;
        if (status & ST_TX_OVERRUN) tx_overrun = 0; /* reported now; set again if this drops */
        send_frame(frame_buf, proto_encode_sample(frame_buf, tx_seq, &s));
    }
    if ((ticks_processed & 15u) == 0) { /* the debugger's view, 125 times a second */
        static uint16_t seen[5]; /* the ISR's 16-bit counters at the last fold */
        static uint32_t rx_taken_total, rx_starts_total;
        uint16_t now16[5];
        cli();
        now16[0] = rx_taken;
        now16[1] = rx_ring_full;
        now16[2] = rx_overruns;
        now16[3] = rx_throttled;
        now16[4] = rx_sync_starts;
        sei();
        uint16_t d[5];
        for (uint8_t i = 0; i < 5; i++) d[i] = (uint16_t)(now16[i] - seen[i]);
        memcpy(seen, now16, sizeof seen);
        rx_taken_total += d[0];
        rx_starts_total += d[4];
        fw_diag.rx_overflows += d[1];
        fw_diag.rx_overruns += d[2];
        fw_diag.rx_throttled += d[3];
        memcpy((void *)&fw_diag.rx, &decoder.stats, sizeof decoder.stats);
        /* filtered: taken by the interrupt, never put in the ring (decoded, still in the ring,
         * or lost on a full ring). They are part of the host's stream: counted as the decoder
         * would (skipped garbage), so the accounting matches the unfiltered stream's. (The
         * taken count lags by up to a tick: a transient excess is not counted yet.) */
        uint32_t pushed = decoder.stats.bytes_in + (uint8_t)((rx_head - rx_tail) & (RX_RING_SIZE - 1u)) +
                          fw_diag.rx_overflows;
        /* budget units: 1 per filtered byte (the pushed first sync bytes were counted so), 2
         * per other forwarded byte */
        uint32_t fwd2 = 2u * (pushed - rx_starts_total) + rx_starts_total;
        if (rx_taken_total > fwd2) fw_diag.rx_filtered = rx_taken_total - fwd2;
        fw_diag.rx.bytes_in += fw_diag.rx_filtered;
        fw_diag.rx.bytes_skipped += fw_diag.rx_filtered;
        fw_diag.frames_dropped = frames_dropped;
        fw_diag.encoder_errors = encoder_errors;
        fw_diag.ticks = ticks_processed;
        fw_diag.ticks_missed = ticks_missed;
        fw_diag.adc_overruns = adc_overruns;
        fw_diag.reset_flags = reset_reason;
    }
}

/* ------------------------------------------------------------------ start-up */
static void hw_init(void) {
    /* Driver off before anything else (never resume on reboot, protocol 5.3). */
    DRV_EN_DDR |= _BV(DRV_EN_BIT);
    driver_enable(0);
    DRV_DIR_DDR |= _BV(DRV_DIR_BIT);
    DRV_DIR_PORT &= (uint8_t)~_BV(DRV_DIR_BIT);
    pwm_init();

    /* UART: set U2X before UBRR (baud computed from both). */
    UCSR0A = _BV(U2X0);
    UBRR0H = (uint8_t)(UART_UBRR >> 8);
    UBRR0L = (uint8_t)UART_UBRR;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    /* SPI master, mode 1 (ADS131M02 and AS5048A), f_cpu / 2 = 8 MHz. */
    SPI_PORT |= _BV(CS_ADC_BIT) | _BV(CS_ENC_BIT);
    SPI_DDR |= _BV(SPI_SCK) | _BV(SPI_MOSI) | _BV(CS_ADC_BIT) | _BV(CS_ENC_BIT);
    SPCR = _BV(SPE) | _BV(MSTR) | _BV(CPHA);
    SPSR = _BV(SPI2X);

    /* ADC: AVcc reference, /64 = 250 kHz, interrupt per conversion (3 channels per tick). */
    ADCSRA = _BV(ADEN) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1);

    /* Tachometer: rising edge interrupt, pull-up for an open-collector Hall sensor. */
    TACH_PORT |= _BV(TACH_BIT);
    EICRA = _BV(ISC01) | _BV(ISC00); /* INT0 on both boards */
    EIMSK = _BV(INT0);

    /* Timer1: CTC at the sample rate, 0.5 us resolution. */
    TCCR1A = 0;
    TCCR1B = _BV(WGM12) | _BV(CS11);
    OCR1A = TIMER1_TOP;
    TIMSK1 = _BV(OCIE1A);
}

int main(void) {
    reset_reason = MCUSR; /* why the chip (re)started: reported in HELLO, protocol v2 */
    MCUSR = 0;
    wdt_disable();
    hw_init();
    proto_decoder_init(&decoder);
    sei();
    send_hello(); /* link-up announcement; streaming waits for the first host frame */
    wdt_enable(WDTO_60MS); /* a hung main loop resets the chip, which leaves the driver off */
    set_sleep_mode(SLEEP_MODE_IDLE);
    for (;;) {
        wdt_reset();
        /* Idle: sleep until a tick is pending. The UART interrupts wake the CPU 36 times a tick
         * while streaming, so this inner loop is kept to a one-byte test. */
        cli();
        while (!tick_pending) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
            cli();
        }
        tick_pending = 0;
        uint32_t due = tick_count;
        sei();
        /* A tick that ran long (the control step every CONTROL_DIV ticks can) is caught up,
         * but a main loop more than TICK_BACKLOG_MAX ticks behind skips (and counts) ticks
         * instead of replaying a backlog, so SAMPLE times stay within 1 ms of the instants
         * they name. */
        while (ticks_done != due) {
            uint32_t behind = due - ticks_done;
            if (behind > TICK_BACKLOG_MAX) {
                ticks_missed += behind - TICK_BACKLOG_MAX;
                ticks_done = due - TICK_BACKLOG_MAX;
            }
            ticks_done++;
            uint16_t c0 = TCNT1;
            tick();
            uint16_t c1 = TCNT1;
            /* Timer1 counts 0 .. TIMER1_TOP at 2 MHz: 8 CPU cycles a count */
            uint16_t dt = c1 >= c0 ? (uint16_t)(c1 - c0) : (uint16_t)(c1 + TIMER1_TOP + 1u - c0);
            static uint32_t sum16;
            sum16 += dt;
            if ((uint32_t)dt * 8u > fw_diag.tick_cycles_max) fw_diag.tick_cycles_max = (uint32_t)dt * 8u;
            if ((ticks_processed & 15u) == 15u) {
                fw_diag.tick_cycles_avg = sum16 / 2u; /* x 8 cycles / 16 ticks */
                sum16 = 0;
            }
            ticks_processed++;
            wdt_reset();
        }
    }
}
