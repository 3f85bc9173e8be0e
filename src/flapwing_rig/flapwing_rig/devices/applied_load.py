"""Known static loads on the virtual and the emulated bench: the load file.

A calibration needs known loads hung on the load cell. On the virtual rig (in-process, the
``virtual_rig`` tool behind a pty, and the plant of ``emulated_mcu``) a small JSON file plays the
masses and the operator: ``{"force_x_n": 0.196, "force_z_n": 0.0, "flap_deg": null}``. The
device polls it (:class:`AppliedLoadFile`, every 20 ms of device time) and adds the force to the
wing loads *before* the sensor model (mount dynamics, cross-talk, gains, offsets, noise and
drift of the bench file), so the counts are what that bench would read; ``flap_deg`` holds the
wing at an angle (the flap-angle step's stroke stops; null: the mechanism's own angle).
``calibrate --load-file PATH`` writes it (:func:`write_applied_load`, atomically). A missing
file means no load; a malformed one keeps the last load and is counted.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ['AppliedLoad', 'AppliedLoadFile', 'write_applied_load']


@dataclass(frozen=True)
class AppliedLoad:
    """A static load on the bench.

    Attributes:
        force_x_n: Force along x (thrust axis, + forward) [N].
        force_z_n: Force along z (lift axis, + up) [N].
        flap_deg: Wing held at this flap angle [deg] (None: not held).
    """

    force_x_n: float = 0.0
    force_z_n: float = 0.0
    flap_deg: float | None = None


def write_applied_load(path: str | Path, load: AppliedLoad) -> None:
    """Write the load file atomically (write a temporary file, then rename)."""
    p = Path(path)
    tmp = p.with_name(f'.{p.name}.{os.getpid()}.tmp')
    tmp.write_text(json.dumps({'force_x_n': load.force_x_n, 'force_z_n': load.force_z_n,
                               'flap_deg': load.flap_deg}) + '\n')  # fmt: skip
    tmp.replace(p)


class AppliedLoadFile:
    """Polls a load file; :meth:`poll` returns the load when the file changed.

    Args:
        path: The file (it need not exist yet: no load until it does).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.errors = 0
        self.last_error = ''
        self._stamp: tuple[int, int] | None = None

    def poll(self) -> AppliedLoad | None:
        """The new load if the file changed since the last poll (a removed file: no load)."""
        try:
            st = self.path.stat()
        except OSError:
            if self._stamp is None:
                return None
            self._stamp = None
            return AppliedLoad()
        stamp = (st.st_mtime_ns, st.st_size)
        if stamp == self._stamp:
            return None
        self._stamp = stamp
        try:
            data = json.loads(self.path.read_text())
            fx = float(data.get('force_x_n', 0.0))
            fz = float(data.get('force_z_n', 0.0))
            hold = data.get('flap_deg')
            flap = None if hold is None else float(hold)
            if not all(math.isfinite(v) for v in (fx, fz, flap if flap is not None else 0.0)):
                msg = 'not finite'
                raise ValueError(msg)
        except (OSError, ValueError, TypeError, AttributeError) as err:
            self.errors += 1
            self.last_error = f'{self.path}: {err}'
            return None
        return AppliedLoad(fx, fz, flap)
