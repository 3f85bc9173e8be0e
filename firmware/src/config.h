/*
 * Board, pin map and firmware constants of the flapwing rig firmware.
 *
 * The pin map is the one of docs/bench-hardware.md (Arduino Mega 2560; Uno variant below).
 * Numbers without a source are bench-plausible choices that match the virtual rig's defaults
 * (flapwing_rig.devices.virtual_rig.FirmwareParams / MotorParams), so a host configured for the
 * virtual rig drives this board unchanged.
 */
#ifndef FLAPWING_CONFIG_H
#define FLAPWING_CONFIG_H

#ifndef F_CPU
#define F_CPU 16000000UL /* Arduino Mega 2560 / Uno crystal [Hz] */
#endif

/* ---- identity (HELLO) */
#define FW_VERSION_MAJOR 1
#define FW_VERSION_MINOR 1
#define FW_VERSION_PATCH 0
#define FW_DEVICE_ID 0x00002560UL /* serial number; set per board */
#define FW_MODEL "flapwing-avr"   /* <= 16 ASCII characters */

/* ---- link: 1 Mbaud is exact at 16 MHz with U2X (UBRR = 1); 2 kHz x 36 B = 72 kB/s fits the
 * 100 kB/s of 8N1 (the Mega's 16U2 USB bridge supports 1 Mbaud). */
#define UART_BAUD 1000000UL
#define UART_UBRR ((F_CPU / (8UL * UART_BAUD)) - 1UL)

/* ---- timing */
#define SAMPLE_RATE_HZ 2000u /* SAMPLE frames per second, from Timer1 in CTC mode */
#define TICK_US (1000000UL / SAMPLE_RATE_HZ)
/* Motor control (ramps, frequency loop, stall check) runs every CONTROL_DIV ticks (250 Hz):
 * its soft-float arithmetic at 2 kHz would not fit the 8000-cycle tick next to the stream. At
 * every 4th tick (500 Hz) the main loop needed 8,500 cycles a tick with the motor running in
 * FREQUENCY mode (emulated chip: 1,880 ticks/s, falling behind the 2 kHz timer without end).
 * 4 ms is still far below the motor's 0.25 s time constant and the flap period (>= 50 ms). */
#define CONTROL_DIV 8u
/* A main loop at most this many ticks late catches up; later, it skips ticks (counted in
 * fw_diag.ticks_missed): device time is Timer1's, never the count of ticks processed. */
#define TICK_BACKLOG_MAX 2u
#define CONTROL_HZ (SAMPLE_RATE_HZ / CONTROL_DIV)
#define TIMER1_PRESCALE 8u /* 2 MHz timer clock: 0.5 us resolution of device_time_us */
#define TIMER1_TOP ((F_CPU / TIMER1_PRESCALE / SAMPLE_RATE_HZ) - 1UL)
#define TIMER1_TICKS_PER_US (F_CPU / TIMER1_PRESCALE / 1000000UL)
#define WATCHDOG_MS 200u  /* device watchdog announced in HELLO (protocol section 5.1) */
#define TACH_TIMEOUT_US 2000000UL /* no pulse for 2 s: period reported as 0 */
#define TACH_PULSES_PER_REV 1u

/* ---- motor driver PWM: 20 kHz (inaudible), fast PWM with TOP in ICR */
#define PWM_HZ 20000UL
#define PWM_TOP ((F_CPU / PWM_HZ) - 1UL)

/* ---- command limits (protocol section 5.4), as the virtual rig's FirmwareParams */
#define LIMIT_VOLTAGE_V 12.0f
#define LIMIT_FREQUENCY_HZ 12.0f
#define LIMIT_RAMP_V_PER_S 100.0f
#define LIMIT_RAMP_HZ_PER_S 100.0f

/* ---- nominal motor constants for the frequency loop's feed-forward and the stall check:
 * f_ss = K (V - V0) (virtual rig MotorParams: 1.25 Hz/V, 1 V dead band, tau 0.25 s). The
 * PI loop on the tachometer removes the error of these nominal values. */
#define MOTOR_HZ_PER_V 1.25f
#define MOTOR_DEADBAND_V 1.0f
#define MOTOR_TAU_S 0.25f
#define FREQ_KP_V_PER_HZ 0.4f
#define FREQ_KI_V_PER_HZ_S 1.5f
#define FREQ_I_LIMIT_V 4.0f

/* ---- protections */
/* Extra time without pulses before STALL (protocol 5.5). 1 s, not the virtual rig's 0.3 s:
 * from rest under a ramp the first pulse comes only after a whole revolution, later still on
 * a motor slower than the nominal map. */
#define STALL_DETECT_S 1.0f
#define OVER_FORCE_COUNTS 7000000L     /* |tared load counts| above this: OVER_FORCE trip */
#define LOAD_FULL_SCALE_COUNTS 8388607UL /* 24-bit ADC rail (ADS131M02: 2^23 - 1) */

/* ---- analog front end on the AVR's 10-bit ADC (AVcc = 5 V reference) */
#define ADC_VREF_MV 5000L
#define ADC_CH_SUPPLY 0  /* A0: supply voltage through 47k/10k divider */
#define ADC_CH_MOTOR_V 1 /* A1: motor terminal voltage, 47k/10k divider + RC low-pass */
#define ADC_CH_CURRENT 2 /* A2: INA180A3 (gain 100) across a 10 mOhm shunt: 1 V/A */
#define VDIV_NUM 57L     /* (47k + 10k) / 10k = 5.7, as a fraction 57/10 */
#define VDIV_DEN 10L
#define CURRENT_MA_PER_MV 1L /* 1 V/A: 1 mA per mV at the pin */

/* ---- buffers [bytes]; RAM of the ATmega2560 is 8 KiB, of the ATmega328P 2 KiB. uint8_t ring
 * indices (the UART interrupts are the hot path: 36 TX bytes a tick): at most 256. The TX ring
 * holds 7 SAMPLE frames (3.5 ms of stream), more than the link (50 bytes a tick) ever falls
 * behind by the few replies a tick's commands can add. */
#define TX_RING_SIZE 256u
#if defined(__AVR_ATmega328P__)
#define RX_RING_SIZE 128u
#else
#define RX_RING_SIZE 256u
#endif

/* ---- host input per tick (issue 31): bounded work, so no input rate starves the sampling loop
 * or trips the AVR watchdog. The UART interrupt takes at most RX_ISR_BUDGET bytes a tick (the
 * 1 Mbaud link carries 50 a tick; the rest is lost in the UART, counted as overruns) and passes
 * only candidate-frame bytes on; the main loop decodes at most RX_DECODE_BUDGET ring bytes a
 * tick. Measured with benchmarks/link_fuzz.py (firmware/README.md, CPU budget). */
#define RX_ISR_BUDGET 32u
#define RX_DECODE_BUDGET 6u
#define RX_DECODE_CHECKS 1u /* candidate frames CRC-checked a tick at most (2: 1,809 SAMPLE/s at 20 kB/s of fuzz) */

#endif
