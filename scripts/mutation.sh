#!/usr/bin/env bash
# Mutation testing of the rig's safety core with mutmut 3 (requirements/mutation.txt).
#
#   scripts/mutation.sh            # full run (~45 min on 2 shared cores), summary at the end
#   scripts/mutation.sh 'flapwing_rig.safety*'   # only these mutants (mutmut name globs)
#   scripts/mutation.sh --results  # only print the summary of the last run
#
# Mutates flapwing_rig/safety.py, flapwing_rig/protocol.py and flapwing_rig/command_path.py
# (the rig node's ROS-free command path), as configured in pyproject.toml [tool.mutmut], against
# the unit tests listed there. mutmut 3 derives module names from paths under src/, so the
# package is staged in out/mutation/src/flapwing_rig (with the tests and the [tool.mutmut]
# section) and mutmut runs there; its mutants/ directory stays inside the stage. Not part of
# `make test`. The result is recorded in docs/rig-node.md ("Mutation testing").
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
if [[ "${1:-}" == -h || "${1:-}" == --help ]]; then
  sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
  exit 0
fi
set +u  # the colcon setup scripts read unset variables
# shellcheck disable=SC1091
source scripts/env.sh >/dev/null
set -u
stage=$root/out/mutation
if [[ "${1:-}" != --results ]]; then
  echo "[mutation] installing $(cat requirements/mutation.txt)"
  python -m pip install -q -r requirements/mutation.txt
  echo "[mutation] staging the package and tests in $stage"
  rm -rf "$stage"
  mkdir -p "$stage/src" "$stage/tests/unit/rig"
  cp -r src/flapwing_rig/flapwing_rig "$stage/src/flapwing_rig"
  find "$stage/src" -name __pycache__ -prune -exec rm -rf {} +
  cp tests/conftest.py tests/support.py "$stage/tests/"
  cp -r tests/unit/rig/data "$stage/tests/unit/rig/"
  python - "$stage" <<'PY'
import sys, tomllib
from pathlib import Path
stage = Path(sys.argv[1])
conf = tomllib.loads(Path('pyproject.toml').read_text())['tool']['mutmut']
for test in conf['pytest_add_cli_args_test_selection']:
    (stage / test).write_text(Path(test).read_text())
def toml(v):
    if isinstance(v, list):
        return '[' + ', '.join(toml(x) for x in v) + ']'
    return '"' + str(v) + '"'
lines = ['[tool.mutmut]'] + [f'{k} = {toml(v)}' for k, v in conf.items()]
lines += ['', '[tool.pytest.ini_options]', 'addopts = ["--strict-markers"]',
          'markers = ["unit: unit tier", "ros: ros tier", "e2e: e2e tier", "slow: slow"]']
(stage / 'pyproject.toml').write_text('\n'.join(lines) + '\n')
PY
  cd "$stage"
  echo "[mutation] mutmut run (progress below)"
  mutmut run "$@" || true
else
  cd "$stage"
fi
mutmut results --all true > results.txt 2>&1 || mutmut results > results.txt 2>&1 || true
python - <<'PY'
import collections, re
from pathlib import Path
counts = collections.defaultdict(collections.Counter)
for line in Path('results.txt').read_text().splitlines():
    m = re.match(r'\s*(flapwing_rig\.\w+)\.\S+__mutmut_\d+: (\w[\w ]*)', line)
    if m:
        counts[m[1]][m[2].strip()] += 1
print('[mutation] per module: killed / total (survived, no tests, timeout, other)')
for mod, c in sorted(counts.items()):
    total = sum(c.values())
    killed = c['killed']
    print(f'  {mod}: {killed}/{total} killed = {100 * killed / total:.1f} % '
          f'(survived {c["survived"]}, no tests {c["no tests"]}, timeout {c["timeout"]}, '
          f'other {total - killed - c["survived"] - c["no tests"] - c["timeout"]})')
print('[mutation] surviving mutants: `cd out/mutation && mutmut show NAME`; list in results.txt')
PY
