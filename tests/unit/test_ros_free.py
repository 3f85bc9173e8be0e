"""The ROS-free layers import without loading rclpy or any generated message module."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# Every module under these packages must stay importable without ROS (architecture.md, Layers).
ROS_FREE_PACKAGES = ['flapwing_sim.core', 'flapwing_rig.bags', 'flapwing_rig.devices']
ROS_FREE_MODULES = [
    'flapwing_rig.protocol',
    'flapwing_rig.safety',
    'flapwing_rig.signal_chain',
    'flapwing_rig.calibration',
    'flapwing_rig.graph',
]

PROBE = """
import importlib, json, pkgutil, sys
names = []
for pkg in {packages!r}:
    mod = importlib.import_module(pkg)
    names.append(pkg)
    for info in pkgutil.walk_packages(mod.__path__, pkg + '.'):
        importlib.import_module(info.name)
        names.append(info.name)
for name in {modules!r}:
    importlib.import_module(name)
    names.append(name)
leaked = sorted(m for m in sys.modules
                if m.split('.')[0] in {{'rclpy', 'rosidl_runtime_c', 'flapwing_msgs', 'std_msgs',
                                       'geometry_msgs', 'rpyutils'}})
print(json.dumps({{'imported': names, 'leaked': leaked}}))
"""


def _probe(packages: list[str], modules: list[str]) -> dict[str, list[str]]:
    code = PROBE.format(packages=packages, modules=modules)
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_core_layers_do_not_load_ros() -> None:
    present = [p for p in ROS_FREE_PACKAGES if _exists(p)]
    result = _probe(present, [m for m in ROS_FREE_MODULES if _exists(m)])
    assert 'flapwing_sim.core' in result['imported']
    assert result['leaked'] == []


def test_probe_detects_a_ros_import() -> None:
    # The guard must be able to fail: importing rclpy in the probe shows up as a leak.
    result = _probe([], ['rclpy'])
    assert 'rclpy' in result['leaked']


def _exists(module: str) -> bool:
    try:
        import importlib.util

        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.parametrize('package', ROS_FREE_PACKAGES)
def test_ros_free_package_exists(package: str) -> None:
    assert _exists(package)
