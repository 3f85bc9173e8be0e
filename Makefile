# flapwing: the two commands of the README, plus their parts.
#   make test   set up (idempotent) and run ruff, mypy and the three pytest tiers
#   make demo   set up (idempotent) and run the whole bench graph against the virtual rig
SHELL := /bin/bash
# DDS discovery never leaves this machine (hard rule); scripts/env.sh sets the same default.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: bootstrap test lint demo clean
bootstrap:
	@bash scripts/bootstrap.sh

lint: bootstrap
	@bash scripts/test.sh --lint-only

test: bootstrap
	@bash scripts/test.sh

demo: bootstrap
	@bash scripts/demo.sh $(ARGS)

clean:
	rm -rf build install log .stamps
