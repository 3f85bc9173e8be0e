#!/usr/bin/env bash
# Print flash and RAM use of a firmware ELF against the chip's size; fail if the ATmega2560
# has less than 25 % RAM headroom (issue 16 target).
set -euo pipefail
size_tool=$1 elf=$2 board=$3
case $board in
  mega2560) flash_total=253952 ram_total=8192 ;;  # 256 KiB minus the 8 KiB bootloader
  uno) flash_total=32256 ram_total=2048 ;;         # 32 KiB minus the 512 B bootloader
  *) echo "unknown board $board" >&2; exit 2 ;;
esac
read -r text data bss _ < <("$size_tool" -A "$elf" | awk '/^\.text/{t=$2} /^\.data/{d=$2} /^\.bss/{b=$2} /^\.noinit/{n=$2} END{print t+0, d+0, b+n+0}')
flash=$((text + data))
ram=$((data + bss))
free_pct=$(( (ram_total - ram) * 100 / ram_total ))
printf '%-9s flash %6d / %6d B (%4.1f %%)   RAM (static) %5d / %5d B (%4.1f %%), headroom %d %%\n' \
  "$board" "$flash" "$flash_total" "$(echo "scale=3; $flash*100/$flash_total" | bc)" \
  "$ram" "$ram_total" "$(echo "scale=3; $ram*100/$ram_total" | bc)" "$free_pct"
if [ "$board" = mega2560 ] && [ "$free_pct" -lt 25 ]; then
  echo "RAM headroom below 25 % on the ATmega2560" >&2; exit 1
fi
