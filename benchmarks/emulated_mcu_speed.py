"""Speed of the emulated chip (issue 16): simulated time per wall second of the simavr harness.

Runs ``firmware/build/flapwing_simavr --free-run`` (no real-time pacing) on the firmware ELF for
``DEVICE_S`` of device time, twice in one command: first idle (no host frame: the firmware
sleeps between its 2 kHz ticks), then streaming (a GET_VERSION starts the 2 kHz SAMPLE stream,
read back through the pty). The physics side is a constant input (no Python physics), so
this is the cost of the compiled loop alone. Prints device seconds per wall second for both
and their ratio; real time needs >= 1.0. Run (after ``make firmware``):
``.venv/bin/python benchmarks/emulated_mcu_speed.py``
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HARNESS = REPO / 'firmware' / 'build' / 'flapwing_simavr'
ELF = REPO / 'firmware' / 'build' / 'mega2560' / 'flapwing.elf'
MAX_BATCH, BATCH, RATE = 64, 40, 2000
DEVICE_S = 10.0
IN_MSG = struct.Struct('<II' + 'iiiiiii' * MAX_BATCH)
OUT_SIZE = struct.calcsize('<II' + 'ii' * MAX_BATCH)
GET_VERSION = bytes.fromhex('a55a01840000000066e0')


def run(stream: bool) -> tuple[float, int]:
    """Device seconds per wall second, and SAMPLE bytes received."""
    link = Path(tempfile.mkdtemp()) / 'mcu'
    ours, theirs = socket.socketpair()
    cmd = [str(HARNESS), '--elf', str(ELF), '--link', str(link), '--phys-fd',
           str(theirs.fileno()), '--batch', str(BATCH), '--lead', '2', '--free-run']  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, pass_fds=(theirs.fileno(),))
    theirs.close()
    assert proc.stdout is not None
    while not proc.stdout.readline().startswith('{"event": "pty"'):
        pass
    received = 0
    stop = threading.Event()

    def reader() -> None:
        nonlocal received
        fd = os.open(link, os.O_RDWR | os.O_NOCTTY)
        os.set_blocking(fd, False)
        next_hello = 0.0
        while not stop.is_set():
            if stream and received < 1000 and time.monotonic() > next_hello:
                os.write(fd, GET_VERSION)  # until the stream has started
                next_hello = time.monotonic() + 0.05
            try:
                received += len(os.read(fd, 65536))
            except BlockingIOError:
                time.sleep(0.001)
        os.close(fd)

    slots = [0, 0, 40, 0, 15000, 0, 0] * BATCH + [0] * 7 * (MAX_BATCH - BATCH)
    n_batches = int(DEVICE_S * RATE / BATCH)
    ours.sendall(IN_MSG.pack(0, BATCH, *slots) + IN_MSG.pack(1, BATCH, *slots))
    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    time.sleep(0.2)
    t0 = time.perf_counter()
    for k in range(2, n_batches + 2):
        buf = b''
        while len(buf) < OUT_SIZE:
            buf += ours.recv(OUT_SIZE - len(buf))
        ours.sendall(IN_MSG.pack(k, BATCH, *slots))
    wall = time.perf_counter() - t0
    ours.close()
    proc.wait(timeout=10)
    stop.set()
    thread.join(timeout=2)
    return DEVICE_S / wall, received


def main() -> int:
    if not (HARNESS.is_file() and ELF.is_file()):
        print('build first: make firmware', file=sys.stderr)
        return 2
    idle, _ = run(stream=False)
    busy, got = run(stream=True)
    if got < 0.9 * 72_000 * DEVICE_S * 0.8:
        print(f'the stream did not run ({got} bytes received): no result', file=sys.stderr)
        return 1
    print(f'idle firmware:      {idle:6.2f} device s per wall s')
    print(f'streaming 2 kHz:    {busy:6.2f} device s per wall s ({got / DEVICE_S / 1e3:.1f} kB/s)')
    print(f'streaming / idle:   {busy / idle:6.3f}   (real time needs streaming >= 1.0)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
