"""Known static loads on the virtual rig: the counts are the sensor model's for the bench file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from flapwing_rig.devices.applied_load import AppliedLoad, AppliedLoadFile, write_applied_load
from flapwing_rig.devices.virtual_bench import load_virtual_bench
from flapwing_rig.devices.virtual_rig import VirtualRig
from flapwing_rig.protocol import GetVersion, Sample, StreamDecoder, encode


def _samples(rig: VirtualRig, decoder: StreamDecoder, n: int) -> np.ndarray:
    frames = [f for f in decoder.feed(rig.advance(n)) if isinstance(f, Sample)]
    return np.array([(s.load_x_counts, s.load_z_counts, s.flap_counts) for s in frames], float)


def test_load_file_gives_the_bench_files_counts(tmp_path: Path) -> None:
    bench_file = tmp_path / 'bench.yaml'
    bench_file.write_text(
        'bench: {gain_x: 1.04, gain_z: 0.97, crosstalk_xz: 0.05, crosstalk_zx: -0.035,\n'
        '        offset_x_n: 0.01, offset_z_n: -0.02}\n'
    )
    load_file = tmp_path / 'load.json'
    cfg = load_virtual_bench(bench_file).rig_config(noise_scale=0.0)
    rig = VirtualRig(dataclasses.replace(cfg, load_file=str(load_file)))
    rig.link_up()
    rig.receive(encode(GetVersion(), seq=1))
    decoder = StreamDecoder()
    s = cfg.sensor
    k = np.diag([s.counts_per_newton_x, s.counts_per_newton_z]) @ s.crosstalk_matrix
    offset = np.array([s.offset_x_counts, s.offset_z_counts])
    assert np.allclose(offset, [12_000 + 0.01 * 208_000, -8_500 - 0.02 * 174_600])
    np.testing.assert_allclose(_samples(rig, decoder, 400)[-1, :2], offset, atol=1.0)
    for force in ((0.5, 0.0), (0.0, 4.0), (-0.2, 1.5)):
        write_applied_load(load_file, AppliedLoad(*force, flap_deg=30.0))
        counts = _samples(rig, decoder, 400)  # 0.2 s: the 120 Hz mount has settled
        np.testing.assert_allclose(counts[-1, :2], offset + k @ np.asarray(force), atol=1.0)
        gamma = np.radians(30.0) * s.flap_counts_per_rad + s.flap_offset_counts
        assert abs(counts[-1, 2] - gamma) <= 0.5
    load_file.unlink()  # a removed file: no load
    np.testing.assert_allclose(_samples(rig, decoder, 400)[-1, :2], offset, atol=1.0)


def test_malformed_load_file_keeps_the_last_load(tmp_path: Path) -> None:
    path = tmp_path / 'load.json'
    watch = AppliedLoadFile(path)
    assert watch.poll() is None
    write_applied_load(path, AppliedLoad(0.1, 0.2))
    assert watch.poll() == AppliedLoad(0.1, 0.2)
    assert watch.poll() is None  # unchanged
    path.write_text('{"force_x_n": "heavy"}')
    assert watch.poll() is None
    assert watch.errors == 1
    assert 'heavy' in watch.last_error or 'could not convert' in watch.last_error
