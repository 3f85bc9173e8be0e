"""The emulated chip's plant (devices/mcu_physics.py) and the emulated_mcu tool's set-up checks."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from flapwing_rig.devices.config import DeviceConfig
from flapwing_rig.devices.mcu_physics import (
    IN_MSG,
    MAX_BATCH,
    OUT_MSG,
    McuBench,
    McuBenchConfig,
    PwmBatch,
)
from flapwing_rig.errors import ConfigError
from flapwing_rig.tools.emulated_mcu import build_parser, find_firmware

REPO = Path(__file__).resolve().parents[3]


def _slots(msg: bytes) -> np.ndarray:
    values = IN_MSG.unpack(msg)
    return np.asarray(values[2:]).reshape(MAX_BATCH, 7)[: values[1]]


def test_message_layouts_match_the_harness_structs() -> None:
    # in_msg_t: 2 x uint32 + 64 x 7 x int32; out_msg_t: 2 x uint32 + 64 x 2 x int32 (harness.c)
    assert IN_MSG.size == 8 + MAX_BATCH * 7 * 4
    assert OUT_MSG.size == 8 + MAX_BATCH * 2 * 4
    src = (REPO / 'firmware' / 'harness' / 'harness.c').read_text()
    assert f'#define MAX_BATCH {MAX_BATCH}' in src


def test_the_plant_is_the_virtual_rig_driven_by_the_applied_voltage() -> None:
    rig = DeviceConfig.from_mapping({'virtual': {'motor': {'hz_per_volt': 1.0}}}).virtual.rig
    bench = McuBench(McuBenchConfig(rig=rig, batch=40))
    first = _slots(bench.step(0.0))
    assert first.shape == (40, 7)
    assert np.all(first[:, 3] == 0)  # no tachometer pulse at rest
    assert np.all(first[:, 4] == 15000)  # supply [mV]
    for _ in range(150):  # 3 s at 9 V: f = 1.0 Hz/V * (9 - 1 V) = 8 Hz, tau 0.25 s
        msg = bench.step(9.0)
    assert bench.rig.state.frequency_hz == pytest.approx(8.0, abs=0.01)
    last = _slots(msg)
    assert np.mean(last[:, 5]) == pytest.approx(9000, abs=50)  # motor voltage [mV], with noise
    assert np.all(last[:, 6] > 500)  # current drawn [mA]
    assert IN_MSG.unpack(msg)[0] == 150  # batch index
    # about 8 pulses per second of device time
    pulses_3s = int(last[-1, 3])
    assert 18 <= pulses_3s <= 24


def test_saturation_toggle_pins_channel_x_at_the_rail() -> None:
    bench = McuBench()
    assert bench.toggle_saturation()
    bench.step(0.0)
    slots = _slots(bench.step(0.0))
    assert np.all(slots[:, 0] == 8_388_607)
    assert not bench.toggle_saturation()
    bench.step(0.0)
    assert np.all(np.abs(_slots(bench.step(0.0))[:, 0]) < 100_000)


def test_pwm_batch_and_applied_voltage() -> None:
    bench = McuBench()
    slots = [500_000, 1] * 20 + [0, 0] * 20 + [0, 0] * (MAX_BATCH - 40)
    pwm = PwmBatch.unpack(OUT_MSG.pack(3, 40, *slots))
    assert pwm.batch == 3
    assert pwm.duty.shape == (40,)
    assert bench.applied_voltage(pwm) == pytest.approx(0.5 * 0.5 * 15.0)
    with pytest.raises(ValueError, match='slots'):
        PwmBatch.unpack(struct.pack('<II', 0, 0) + bytes(OUT_MSG.size - 8))


def test_bad_bench_configuration_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r'supply_v=40.0 is outside \[1, 32\] V'):
        McuBenchConfig(supply_v=40.0)
    with pytest.raises(ConfigError, match=r'batch=0 is outside'):
        McuBenchConfig(batch=0)
    faults = DeviceConfig.from_mapping({'virtual': {'faults': {'corrupt_rate': 0.1}}}).virtual.rig
    with pytest.raises(ConfigError, match='byte faults'):
        McuBenchConfig(rig=faults)


def test_missing_firmware_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r'firmware not built.*make firmware'):
        find_firmware(tmp_path)


def test_help_lists_the_options() -> None:
    text = build_parser().format_help()
    for option in ('--link', '--firmware-dir', '--events', '--motor-hz-per-volt', '--supply-v'):
        assert option in text


def test_realtime_priority_out_of_range_is_refused_with_its_range(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from flapwing_rig.tools import emulated_mcu

    with pytest.raises(SystemExit) as exit_info:
        emulated_mcu.main(['--link', '/tmp/unused-link', '--realtime-priority', '120'])
    assert exit_info.value.code == 2
    assert '--realtime-priority must be in [0, 99] (got 120)' in capsys.readouterr().err


def test_realtime_scheduling_is_set_on_every_thread_or_the_reason_is_given() -> None:
    """SCHED_FIFO on a child process, or (without CAP_SYS_NICE) a message saying why not."""
    import os
    import subprocess

    from flapwing_rig.tools.emulated_mcu import _set_fifo

    child = subprocess.Popen(['sleep', '30'])
    try:
        problem = _set_fifo(child.pid, 5)
        policy = os.sched_getscheduler(child.pid)
        if problem is None:
            assert policy == os.SCHED_FIFO
            assert os.sched_getparam(child.pid).sched_priority == 5
        else:
            assert policy != os.SCHED_FIFO
            assert 'cannot set SCHED_FIFO' in problem
            assert 'normal scheduling' in problem
    finally:
        child.kill()
        child.wait()
