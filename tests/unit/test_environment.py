"""The test session itself obeys the DDS rule and owns a private domain."""

from __future__ import annotations

import os


def test_discovery_is_localhost_only() -> None:
    # The conftest refuses to start otherwise; this keeps the rule visible in the test report.
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_session_has_private_domain_id() -> None:
    domain = int(os.environ['ROS_DOMAIN_ID'])
    assert 0 <= domain <= 232  # valid Fast DDS domain ids for the default port mapping
    assert os.environ['FLAPWING_TEST_DOMAIN_ID'] == str(domain)
