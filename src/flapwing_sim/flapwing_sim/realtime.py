"""Real-time scheduling of a whole process (stdlib only, Linux).

One home for what the simulator node (``realtime_priority``) and ``emulated_mcu``
(``--realtime-priority``) both do: SCHED_FIFO for *every* thread of a process, not only the
time-critical one. A normal-priority thread that holds the GIL or delivers the data (an
executor, the DDS threads, the physics side of the emulated chip) would otherwise delay the
real-time one whenever the machine is loaded (priority inversion).
"""

from __future__ import annotations

import os

__all__ = ['set_fifo']


def set_fifo(pid: int, priority: int) -> OSError | AttributeError | None:
    """Put every thread of process ``pid`` under SCHED_FIFO at ``priority`` (1-99).

    Returns:
        None on success, else the error (typically EPERM without CAP_SYS_NICE or an rtprio
        limit; AttributeError where the platform has no ``os.sched_setscheduler``); the caller
        says what it falls back to.
    """
    try:
        for tid in os.listdir(f'/proc/{pid}/task'):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        return err
    return None
