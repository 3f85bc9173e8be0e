"""Replay a recorded device byte stream with faults; decoded fields must stay within bounds.

The idea of nmea_navsat_driver's ROS 1 test (replay a log, check every field against declared
min/max): ``data/rig_stream_v1_faults.bin`` is 0.5 s of protocol-v1 bytes from the virtual rig at
6 V after a 1.5 s spin-up, with 1 % corrupted, 1 % truncated and 1 % garbage-prefixed frames. It
was made with (see the ``.json`` sidecar, which also holds the faults injected in the window)::

    virtual_rig --record rig_stream_v1_faults.bin --duration 2.0 --record-from 1.5 --voltage 6 \
        --corrupt-rate 0.01 --truncate-rate 0.01 --garbage-rate 0.01 --seed 17

It is a fixed recording on purpose: future decoders must keep reading protocol-v1 streams.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flapwing_rig.devices import DeviceConfig, ReplayDevice, make_device
from flapwing_rig.errors import DeviceLostError, DeviceOpenError
from flapwing_rig.protocol import DeviceFrame, Hello, RejectReason, Sample, Status, StreamDecoder

DATA = Path(__file__).parent / 'data'
STREAM = DATA / 'rig_stream_v1_faults.bin'
RIG_YAML = Path(__file__).resolve().parents[3] / 'src' / 'flapwing_rig' / 'config' / 'rig.yaml'

# Declared bounds of the calibrated fields for this recording (6 V on the default virtual rig:
# 6.25 Hz, stand-in loads with peaks ~0.5 N thrust and ~0.9 N lift, 2 mN noise).
BOUNDS = {
    'thrust_n': (-0.3, 0.8),
    'lift_n': (-1.2, 1.2),
    'flap_angle_deg': (-30.5, 30.5),
    'frequency_hz': (6.1, 6.3),  # 6.25 Hz steady; still settling at 1.5 s (tau 0.25 s)
    'motor_voltage_v': (5.95, 6.05),
    'motor_current_a': (0.0, 5.0),
    # Friction 4.8 W (paper Sec. 6) + wing power >= 0, minus 6 V x 20 mA current noise (4 sigma).
    'electrical_power_w': (4.3, 30.0),
}


@pytest.fixture(scope='module')
def calibration() -> dict:
    return yaml.safe_load(RIG_YAML.read_text())['/**']['ros__parameters']['calibration']


@pytest.fixture(scope='module')
def sidecar() -> dict:
    return json.loads((DATA / (STREAM.name + '.json')).read_text())


def calibrated(samples: list[Sample], cal: dict) -> dict[str, np.ndarray]:
    """The node's conversion, written out from rig.yaml's calibration section."""
    counts = np.array([[s.load_x_counts for s in samples], [s.load_z_counts for s in samples]])
    scale = np.array(cal['load_scale_n_per_count'])[:, None]
    offset = np.array(cal['load_offset_counts'])[:, None]
    f = np.array(cal['crosstalk_matrix']).reshape(2, 2) @ (scale * (counts - offset))
    flap = np.array([s.flap_counts for s in samples], dtype=float)
    period = np.array([s.tach_period_us for s in samples]) * 1e-6
    v = np.array([s.motor_voltage_mv for s in samples]) * 1e-3
    i = np.array([s.motor_current_ma for s in samples]) * 1e-3
    return {
        'thrust_n': f[0],
        'lift_n': f[1],
        'flap_angle_deg': np.degrees(
            cal['flap_scale_rad_per_count'] * (flap - cal['flap_offset_counts'])
        ),
        'frequency_hz': 1.0 / (period * cal['tach_pulses_per_cycle']),
        'motor_voltage_v': v,
        'motor_current_a': i,
        'electrical_power_w': v * i,
    }


def replay_through_device(path: Path) -> tuple[list[DeviceFrame], ReplayDevice]:
    config = DeviceConfig(backend='replay', port=str(path), baud=0, queue_size=100_000)
    device = make_device(config)
    assert isinstance(device, ReplayDevice)
    device.open()
    frames: list[DeviceFrame] = []
    with pytest.raises(DeviceLostError, match='end of replay'):  # end of file = pulled cable
        drain(device, frames, 10.0)
    return frames, device


def drain(device: ReplayDevice, frames: list[DeviceFrame], timeout_s: float) -> None:
    """Poll into ``frames`` until the device raises (or the time is up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frames += device.poll()
        time.sleep(0.002)


def test_replayed_fields_stay_within_declared_bounds(calibration: dict) -> None:
    frames, device = replay_through_device(STREAM)
    device.close()
    samples = [f for f in frames if isinstance(f, Sample)]
    assert len(samples) > 950  # 1000 sent, ~2 % damaged
    fields = calibrated(samples, calibration)
    for name, (lo, hi) in BOUNDS.items():
        values = fields[name]
        assert np.all(np.isfinite(values)), name
        assert lo <= values.min(), (name, values.min())
        assert values.max() <= hi, (name, values.max())
    # The flapping really is in the recording (not a stuck channel): full stroke, both ways.
    assert np.ptp(fields['flap_angle_deg']) > 59.0
    assert np.ptp(fields['lift_n']) > 1.0
    assert fields['electrical_power_w'].mean() > 4.8  # friction alone is 4.8 W
    for s in samples:
        assert s.status & Status.MOTOR_ENABLED
        assert not s.status & (Status.WATCHDOG_TRIPPED | Status.STALL | Status.OVER_FORCE)
        assert not s.status & (Status.SATURATION_X | Status.SATURATION_Z)


def test_replayed_stream_is_continuous_across_the_lost_frames() -> None:
    frames, device = replay_through_device(STREAM)
    device.close()
    samples = [f for f in frames if isinstance(f, Sample)]
    for a, b in itertools.pairwise(samples):
        steps = (b.seq - a.seq) % 65536
        # Lost frames leave holes in seq and device time alike (500 us per sample at 2 kHz).
        assert b.device_time_us - a.device_time_us == 500 * steps
        assert (b.tach_count - a.tach_count) % 65536 <= 1 + steps // 300


def test_bad_frames_in_the_recording_are_counted(sidecar: dict) -> None:
    frames, device = replay_through_device(STREAM)
    stats = device.stats()
    device.close()
    injected = sidecar['rig_stats']
    assert injected['damaged'] > 0
    assert isinstance(frames[0], Hello)  # the capture opens on a link-up
    decoder = stats.decoder
    assert stats.bytes_received == STREAM.stat().st_size == injected['bytes_sent']
    # Every damaged frame is missing from the output and shows up as a sequence gap.
    assert decoder.frames_lost == injected['damaged']
    assert len(frames) + injected['damaged'] == injected['frames_sent']
    # Damage that spared the sync bytes left a rejected candidate behind, counted by reason.
    by_reason = decoder.rejected_by_reason()
    assert sum(by_reason.values()) == decoder.rejected
    assert injected['damaged'] * 0.6 <= decoder.rejected <= injected['damaged']
    assert by_reason[RejectReason.TRUNCATED] > 0
    assert by_reason[RejectReason.BAD_CRC] > 0
    # Garbage bytes are skipped, never decoded.
    assert decoder.bytes_skipped >= injected['garbage']


@pytest.mark.parametrize('chunk', [1, 7, 36, 4096])
def test_replay_decoding_does_not_depend_on_chunking(chunk: int) -> None:
    data = STREAM.read_bytes()
    reference = StreamDecoder()
    expected = reference.feed(data) + reference.flush()
    decoder = StreamDecoder()
    got = []
    for start in range(0, len(data), chunk):
        got += decoder.feed(data[start : start + chunk])
    got += decoder.flush()
    assert got == expected
    assert decoder.stats == reference.stats


def test_paced_replay_runs_at_the_baud_rate(tmp_path: Path) -> None:
    path = tmp_path / 'short.bin'
    path.write_bytes(STREAM.read_bytes()[:7200])  # 7.2 kB = 0.1 s at 720 kbaud (72 kB/s)
    device = ReplayDevice(path, baud=720_000)
    device.open()
    t0 = time.monotonic()
    with pytest.raises(DeviceLostError):
        drain(device, [], 5.0)
    elapsed = time.monotonic() - t0
    device.close()
    assert elapsed == pytest.approx(0.1, abs=0.05)  # pacing granularity 5 ms + poll period
    assert math.isfinite(device.stats().lost_monotonic)


def test_a_missing_replay_file_is_a_clear_open_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceOpenError, match='replay file'):
        ReplayDevice(tmp_path / 'nope.bin').open()
