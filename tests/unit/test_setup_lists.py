"""The set-up's Debian package list: `make test` (and CI) gets every package, `make demo` none.

scripts/apt-packages.txt names each package with the set-ups that need it (``mcu``: the firmware
build and its emulation, ``test``: the test suite); scripts/bootstrap.sh installs, for
``--demo``, no group, for ``--demo --mcu`` the ``mcu`` group, and without options both. A test
that needs a tool gets it from the set-up (hard rule 2), so every package must be in ``test``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GROUPS = {'mcu', 'test'}


def _packages() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for line in (ROOT / 'scripts' / 'apt-packages.txt').read_text(encoding='utf-8').splitlines():
        fields = line.split('#', 1)[0].split()
        if fields:
            out[fields[0]] = set(fields[1:])
    return out


def test_every_package_names_known_groups_and_the_tests_need_all() -> None:
    packages = _packages()
    assert packages, 'no package parsed'
    for name, groups in packages.items():
        assert groups, f'{name}: no set-up named'
        assert groups <= GROUPS, f'{name}: unknown groups {groups - GROUPS}'
        assert 'test' in groups, f'{name}: make test would not install it'
    assert 'chromium' in packages
    assert 'mcu' not in packages['chromium']  # only the browser test needs it
    assert {'gcc-avr', 'simavr', 'avr-libc'} <= {n for n, g in packages.items() if 'mcu' in g}


def test_make_demo_sets_up_for_the_demo_only() -> None:
    make = shutil.which('make')
    if make is None:
        pytest.fail('make is not installed (the set-up needs it)')

    def dry_run(*args: str) -> str:
        cmd = [make, '-n', '-C', str(ROOT), *args]
        return subprocess.run(cmd, capture_output=True, text=True, check=True).stdout

    assert re.search(r'bootstrap\.sh --demo\s*$', dry_run('demo'), re.MULTILINE)
    assert 'bootstrap.sh --demo --mcu' in dry_run('demo', 'ARGS=--mcu --seconds 5')
    assert re.search(r'bootstrap\.sh\s*$', dry_run('bootstrap'), re.MULTILINE)
