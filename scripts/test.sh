#!/usr/bin/env bash
# The README's test command runs this (via `make test`): lint, type-check, then all pytest tiers.
# Extra arguments after `--` go to pytest. `--lint-only` stops after ruff and mypy.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$here"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# install/setup.bash (colcon) reads unset variables: source it without `set -u`.
set +u
# shellcheck disable=SC1091
source scripts/env.sh
set -u
export MPLBACKEND=Agg

echo "== ruff check"; ruff check src tests benchmarks scripts
echo "== ruff format --check"; ruff format --check src tests benchmarks scripts
echo "== mypy"; mypy src/flapwing_sim/flapwing_sim src/flapwing_rig/flapwing_rig
[[ "${1:-}" == "--lint-only" ]] && exit 0
[[ "${1:-}" == "--" ]] && shift

echo "== pytest (unit, ros, e2e)"
set +e
python -m pytest -m "unit or ros or e2e" "$@"
rc=$?
set -e
# pytest exits 5 when it collected no test: that is a broken suite, not a pass.
if [[ $rc -eq 5 ]]; then echo "pytest collected no tests: failing" >&2; exit 1; fi
exit $rc
