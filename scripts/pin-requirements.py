"""Print the pinned requirements of the current venv (``requirements/jazzy.txt``).

``pip freeze`` also lists the egg-info metadata that the ROS wheels carry inside them (``rclpy``,
``std_msgs``, ...); those are not distributions on PyPI, so pinning them breaks a fresh install.
This keeps only real installed distributions (dist-info metadata).
"""

from __future__ import annotations

import importlib.metadata as md


def main() -> None:
    """Print ``name==version`` lines, sorted, one per installed distribution."""
    pins = set()
    for dist in md.distributions():
        path = str(getattr(dist, '_path', ''))
        name = dist.metadata['Name']
        if path.endswith('.egg-info') or name.lower() == 'pip':
            continue
        pins.add(f'{name}=={dist.version}')
    print('\n'.join(sorted(pins, key=str.lower)))


if __name__ == '__main__':
    main()
