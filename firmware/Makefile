# flapwing rig firmware (avr-gcc / avr-libc, Debian packages gcc-avr avr-libc).
#   make              build/mega2560/flapwing.{elf,hex} (+ Uno) and print flash/RAM use
#   make flash PORT=/dev/ttyACM0 [BOARD=mega2560|uno]   flash with avrdude (bootloader)
#   make harness      build/flapwing_simavr (the simavr harness, libsimavr)
#   make codec-host   build/codec_host (the codec compiled for the host: golden-bytes test)
BUILD ?= build
CC_AVR ?= avr-gcc
OBJCOPY ?= avr-objcopy
SIZE ?= avr-size
AVRDUDE ?= avrdude
CC_HOST ?= cc
PORT ?= /dev/ttyACM0
BOARD ?= mega2560
SRC := src/main.c src/proto.c
HDR := src/proto.h src/config.h src/board.h src/crc_table.inc
CFLAGS_AVR := -std=gnu11 -O2 -Wall -Wextra -Werror -ffunction-sections -fdata-sections \
	-DF_CPU=16000000UL -Wl,--gc-sections
HOST_CFLAGS := -std=c11 -O2 -Wall -Wextra -Werror

.PHONY: all firmware flash harness codec-host clean
all: firmware harness codec-host

.DEFAULT_GOAL := all
firmware: $(BUILD)/mega2560/flapwing.hex $(BUILD)/uno/flapwing.hex
	@for b in mega2560 uno; do bash tools/size_report.sh $(SIZE) $(BUILD)/$$b/flapwing.elf $$b; done

$(BUILD)/mega2560/flapwing.elf: $(SRC) $(HDR)
	@mkdir -p $(dir $@)
	$(CC_AVR) -mmcu=atmega2560 $(CFLAGS_AVR) -o $@ $(SRC)
$(BUILD)/uno/flapwing.elf: $(SRC) $(HDR)
	@mkdir -p $(dir $@)
	$(CC_AVR) -mmcu=atmega328p $(CFLAGS_AVR) -o $@ $(SRC)
%.hex: %.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

# Flashing a real board over its bootloader (cannot run without hardware).
flash: $(BUILD)/$(BOARD)/flapwing.hex
	@command -v $(AVRDUDE) >/dev/null || { echo "avrdude not found: sudo apt-get install avrdude" >&2; exit 1; }
	@if [ "$(BOARD)" = uno ]; then \
	  $(AVRDUDE) -p atmega328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i; \
	else \
	  $(AVRDUDE) -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i; \
	fi

harness: $(BUILD)/flapwing_simavr
$(BUILD)/flapwing_simavr: harness/harness.c src/proto.c src/proto.h src/crc_table.inc
	@mkdir -p $(BUILD)
	$(CC_HOST) $(HOST_CFLAGS) -D_GNU_SOURCE -I/usr/include/simavr -Isrc -o $@ harness/harness.c \
		src/proto.c -lsimavrparts -lsimavr -lelf -lpthread -lutil

codec-host: $(BUILD)/codec_host
$(BUILD)/codec_host: host/codec_host.c src/proto.c src/proto.h src/crc_table.inc
	@mkdir -p $(BUILD)
	$(CC_HOST) $(HOST_CFLAGS) -Isrc -o $@ host/codec_host.c src/proto.c

clean:
	rm -rf $(BUILD)
