# flapwing: the two commands of the README, plus their parts.
#   make test   set up (idempotent) and run ruff, mypy and the three pytest tiers
#   make demo   set up what the demo needs (idempotent) and run the whole bench graph against
#               the virtual rig
#   make firmware / make flash PORT=/dev/ttyACM0   the rig microcontroller's firmware
SHELL := /bin/bash
# DDS discovery never leaves this machine (hard rule); scripts/env.sh sets the same default.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: bootstrap test lint demo clean firmware flash
bootstrap:
	@bash scripts/bootstrap.sh

lint: bootstrap
	@bash scripts/test.sh --lint-only

test: bootstrap
	@bash scripts/test.sh

# The demo's set-up installs only what the demo needs: no chromium, and the AVR toolchain,
# simavr and the firmware only with ARGS=--mcu (scripts/bootstrap.sh --demo [--mcu]).
demo:
	@bash scripts/bootstrap.sh --demo $(if $(filter --mcu,$(ARGS)),--mcu)
	@bash scripts/demo.sh $(ARGS)

# The bench microcontroller's firmware (firmware/README.md): ELF + HEX, flash/RAM use printed.
firmware:
	@$(MAKE) -s -C firmware all

# Flash a real board (cannot run here): make flash PORT=/dev/ttyACM0 [BOARD=mega2560|uno]
flash:
	@$(MAKE) -s -C firmware flash PORT=$(PORT) BOARD=$(BOARD)

clean:
	rm -rf build install log .stamps firmware/build
