/*
 * Pin map (docs/bench-hardware.md). ATmega2560 (Arduino Mega 2560) is the reference board; the
 * ATmega328P (Uno) variant uses the same peripherals where they exist.
 *
 *                     Mega 2560            Uno (328P)
 *   UART to host      USART0 PE0/PE1 (D0/D1) USART0 PD0/PD1
 *   motor PWM         OC3A  PE3 (D5)        OC2B PD3 (D3)  (8-bit Timer2, 20 kHz, 100 steps)
 *   driver enable     PH4 (D7, SLP)         PD7 (D7)
 *   driver direction  PH5 (D8, DIR)         PB0 (D8)
 *   tachometer        INT0  PD0 (D21)       INT0 PD2 (D2)
 *   SPI SCK/MOSI/MISO PB1/PB2/PB3 (D52/51/50) PB5/PB3/PB4 (D13/11/12)
 *   load ADC CS       PB0 (D53)             PB2 (D10)
 *   flap encoder CS   PB4 (D10)             PB1 (D9)
 *   analog            A0 supply, A1 motor voltage, A2 motor current (both boards)
 */
#ifndef FLAPWING_BOARD_H
#define FLAPWING_BOARD_H

#include <avr/io.h>

#if defined(__AVR_ATmega2560__)
#define BOARD_NAME "mega2560"
#define DRV_EN_PORT PORTH
#define DRV_EN_DDR DDRH
#define DRV_EN_BIT PH4
#define DRV_DIR_PORT PORTH
#define DRV_DIR_DDR DDRH
#define DRV_DIR_BIT PH5
#define PWM_DDR DDRE
#define PWM_BIT PE3
#define SPI_DDR DDRB
#define SPI_PORT PORTB
#define SPI_SCK PB1
#define SPI_MOSI PB2
#define SPI_MISO PB3
#define CS_ADC_BIT PB0
#define CS_ENC_BIT PB4
#define TACH_PORT PORTD
#define TACH_BIT PD0 /* INT0; D21 has the board's 10k pull-up (I2C), fine for an open collector */
#define TACH_VECT INT0_vect
#define UART_RX_VECT USART0_RX_vect
#define UART_UDRE_VECT USART0_UDRE_vect
#elif defined(__AVR_ATmega328P__)
#define BOARD_NAME "uno"
#define DRV_EN_PORT PORTD
#define DRV_EN_DDR DDRD
#define DRV_EN_BIT PD7
#define DRV_DIR_PORT PORTB
#define DRV_DIR_DDR DDRB
#define DRV_DIR_BIT PB0
#define PWM_DDR DDRD
#define PWM_BIT PD3
#define SPI_DDR DDRB
#define SPI_PORT PORTB
#define SPI_SCK PB5
#define SPI_MOSI PB3
#define SPI_MISO PB4
#define CS_ADC_BIT PB2
#define CS_ENC_BIT PB1
#define TACH_PORT PORTD
#define TACH_BIT PD2
#define TACH_VECT INT0_vect
#define UART_RX_VECT USART_RX_vect
#define UART_UDRE_VECT USART_UDRE_vect
#else
#error "unsupported MCU: build for atmega2560 or atmega328p"
#endif

#endif
