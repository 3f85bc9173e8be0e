"""Session-wide guards and fixtures shared by all three test tiers.

* Tier markers come from the directory: tests/unit -> ``unit``, tests/ros -> ``ros``,
  tests/e2e -> ``e2e``. A test elsewhere is a collection error, so nothing is silently deselected.
* DDS must stay on this machine: the session refuses to start unless
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, and it reserves a private ``ROS_DOMAIN_ID`` (through
  ``domain_coordinator``) that every in-process context and every child process inherits.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

TIERS = ('unit', 'ros', 'e2e')
_TESTS = Path(__file__).parent
_domain_cm: Any = None


def pytest_configure(config: pytest.Config) -> None:
    """Enforce localhost discovery and reserve a domain id before any test imports rclpy."""
    global _domain_cm
    value = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')
    if value != 'LOCALHOST':
        msg = (
            f'ROS_AUTOMATIC_DISCOVERY_RANGE is {value!r}; tests must run with LOCALHOST '
            'so that no DDS '
            'discovery traffic leaves this machine. Run them through `make test` or '
            '`source scripts/env.sh`.'
        )
        raise pytest.UsageError(msg)
    if 'FLAPWING_TEST_DOMAIN_ID' not in os.environ:
        try:
            import domain_coordinator

            _domain_cm = domain_coordinator.domain_id()
            domain = int(_domain_cm.__enter__())
        except ImportError:  # pure-Python checkout without the ROS wheels
            domain = 50 + os.getpid() % 50
        os.environ['FLAPWING_TEST_DOMAIN_ID'] = str(domain)
    os.environ['ROS_DOMAIN_ID'] = os.environ['FLAPWING_TEST_DOMAIN_ID']


def pytest_unconfigure(config: pytest.Config) -> None:
    """Release the reserved domain id."""
    if _domain_cm is not None:
        _domain_cm.__exit__(None, None, None)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Attach the tier marker from the test's directory."""
    for item in items:
        rel = Path(str(item.path)).resolve().relative_to(_TESTS.resolve())
        tier = rel.parts[0]
        if tier not in TIERS:
            msg = f'{rel}: tests live under tests/unit, tests/ros or tests/e2e'
            raise pytest.UsageError(msg)
        item.add_marker(getattr(pytest.mark, tier))


@pytest.fixture
def ros_domain_id() -> int:
    """The ROS domain id reserved for this test session."""
    return int(os.environ['ROS_DOMAIN_ID'])


@pytest.fixture
def ros_context(ros_domain_id: int) -> Iterator[Any]:
    """A fresh, initialised rclpy context for one test; shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def executor(ros_context: Any) -> Iterator[Any]:
    """A single-threaded executor bound to the test's own context."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ros_context)
    try:
        yield ex
    finally:
        for node in list(ex.get_nodes()):
            ex.remove_node(node)
            node.destroy_node()
        ex.shutdown(timeout_sec=1.0)
