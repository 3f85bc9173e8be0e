"""``python -m flapwing_rig.cli``: the ``ros2`` command of the wheel-only install."""

import sys

from flapwing_rig.cli import main

sys.exit(main())
