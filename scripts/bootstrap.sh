#!/usr/bin/env bash
# Idempotent set-up of the flapwing workspace on a machine with only Python 3.11, pip and apt:
#   0. the Debian packages of scripts/apt-packages.txt (AVR toolchain, simavr, chromium) that
#      this set-up needs;
#   1. a venv in .venv with the pinned ROS 2 Jazzy wheels and tools (requirements/jazzy.txt);
#   2. the one CMake-export patch the interface wheels need (their exported targets name the
#      wheels' build machine; step 2 below);
#   3. colcon build --symlink-install of src/ into install/;
#   4. the firmware ELF/HEX and its simavr harness (make -C firmware; incremental).
#   5. the numba kernels of the model compiled into their on-disk cache.
# Usage: bootstrap.sh [--demo [--mcu]]. Without options everything (what `make test` and CI
# need). --demo: only what `make demo` needs (no Debian package, no firmware); --mcu adds the
# AVR toolchain, simavr and the firmware build (the demo's --mcu option).
# Each step is skipped when its inputs have not changed, so a second run on an up-to-date tree
# takes about a second. On a bench PC with ROS 2 from apt, do not use this script: see README.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$here"
venv="$here/.venv"
stamps="$here/.stamps"
mkdir -p "$stamps"
# One set-up at a time: two shells (or a test run and a demo) starting together would otherwise
# run pip or colcon over each other's files.
exec 9>"$stamps/lock"
if ! flock -n 9; then
  printf '[bootstrap] waiting for another set-up in this workspace to finish\n'
  flock 9
fi
log() { printf '[bootstrap] %s\n' "$*"; }
py=${FLAPWING_PYTHON:-python3.11}

# The set-up's needs: the groups of scripts/apt-packages.txt ("mcu", "test") it installs.
needs=(mcu test)
if (($#)); then
  needs=()
  for arg in "$@"; do
    case $arg in
      --demo) ;;
      --mcu) needs=(mcu) ;;
      *) printf 'usage: bootstrap.sh [--demo [--mcu]]\n' >&2; exit 2 ;;
    esac
  done
fi
needs_group() { local g; for g in "${needs[@]}"; do [[ $g == "$1" ]] && return 0; done; return 1; }

# 0. Debian packages (scripts/apt-packages.txt): the AVR toolchain, simavr, chromium, as needed.
apt_want=()
while read -r pkg groups; do
  for g in $groups; do
    if needs_group "$g"; then apt_want+=("$pkg"); break; fi
  done
done < <(sed -e 's/#.*//' -e '/^[[:space:]]*$/d' scripts/apt-packages.txt)
apt_missing=()
for p in "${apt_want[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || apt_missing+=("$p")
done
if ((${#apt_missing[@]})); then
  if [[ $(id -u) -eq 0 ]]; then sudo_=(); elif sudo -n true 2>/dev/null; then sudo_=(sudo -n); else sudo_=(none); fi
  if [[ "${sudo_[0]:-}" == none ]] || ! command -v apt-get >/dev/null; then
    log "missing Debian packages: ${apt_missing[*]}"
    log "install them with:  sudo apt-get update && sudo apt-get install -y ${apt_missing[*]}"
    exit 1
  fi
  log "installing Debian packages: ${apt_missing[*]}"
  "${sudo_[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_[@]}" apt-get install -y -qq --no-install-recommends "${apt_missing[@]}" >/dev/null
elif ((${#apt_want[@]})); then
  log "Debian packages present"
else
  log "no Debian package needed for this set-up"
fi

# 1. venv + pinned wheels (keyed on the requirements file's hash).
req_hash=$(sha256sum requirements/jazzy.txt | cut -c1-16)
if [[ ! -x "$venv/bin/python" || "$(cat "$stamps/venv" 2>/dev/null)" != "$req_hash" ]]; then
  log "creating venv and installing pinned wheels (about a minute on a fresh machine)"
  [[ -x "$venv/bin/python" ]] || "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r requirements/jazzy.txt
  echo "$req_hash" > "$stamps/venv"
  rm -f "$stamps/patch" "$stamps/build"
else
  log "venv up to date"
fi

# 2. CMake-export patch: the interface wheels' exported targets name the build machine's
#    /opt/python prefix; point them at this venv's Python include dir and site-packages.
if [[ ! -f "$stamps/patch" ]]; then
  inc=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  mapfile -t files < <(grep -l '/opt/python/cp311-cp311' "$venv"/share/*/cmake/*.cmake 2>/dev/null || true)
  if ((${#files[@]})); then
    sed -i -e "s#/opt/python/cp311-cp311/include/python3.11#$inc#g" \
           -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages#$site#g" "${files[@]}"
    log "patched ${#files[@]} CMake export files"
  fi
  touch "$stamps/patch"
fi

# 3. colcon build, only when a source under src/ changed since the last successful build (caches
#    that the tools write into src/ do not count).
if [[ ! -f "$stamps/build" || ! -d install ]] || [[ -n "$(find src \( -name __pycache__ -o -name .ruff_cache -o -name '*.egg-info' \) -prune \
          -o -newer "$stamps/build" -print -quit)" ]]; then
  log "colcon build"
  export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
  export PATH="$venv/bin:$PATH"
  # rclpy's wheels need their libraries on the loader path for the generators run at build time.
  export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
  "$venv/bin/colcon" --log-base log build --symlink-install \
    --event-handlers console_cohesion- status- summary+ \
    --cmake-args -DPython3_EXECUTABLE="$venv/bin/python" -DBUILD_TESTING=OFF -Wno-dev
  touch "$stamps/build"
else
  log "workspace build up to date"
fi

# 4. firmware/ (make is incremental: a no-op when nothing changed); not for the plain demo.
if ! needs_group mcu; then
  log "firmware not needed for this set-up (make demo ARGS=--mcu builds it)"
elif make -s -C firmware all >"$stamps/firmware.log" 2>&1; then
  log "firmware built: $(grep -m1 '^mega2560' "$stamps/firmware.log" || echo 'up to date')"
else
  cat "$stamps/firmware.log" >&2
  log "firmware build failed (the AVR toolchain and simavr come from scripts/apt-packages.txt)"
  exit 1
fi

# 5. Compile the model kernels (numba) into the on-disk cache once, here, so that the first
#    node or `model` call compiles nothing (flapwing_sim/core/kernel.py: cache location). The
#    installed package and the source tree (benchmarks) import the kernel through different
#    paths; the cache is keyed by the resolved path (flapwing_sim/core/kernel_cache.py), so one
#    warm-up serves both. Repeated after a rebuild or an edit of the kernel module (numba then
#    recompiles, about 30 s: a node started by a test would spend that in its start-up and miss
#    its ready timeout).
kernel_src="$here/src/flapwing_sim/flapwing_sim/core/kernel.py"
if [[ ! -f "$stamps/kernel" || "$stamps/build" -nt "$stamps/kernel" \
      || "$kernel_src" -nt "$stamps/kernel" ]]; then
  log "compiling the model kernels into the cache (first time about 30 s)"
  (set +u; export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; source scripts/env.sh; set -u
   python -c 'from flapwing_sim.core.warmup import main; main()')
  touch "$stamps/kernel"
else
  log "model kernels cached"
fi
log "ready: source scripts/env.sh"
