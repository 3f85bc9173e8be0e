"""ROS-free signal chain of the rig node: calibration, device time, flap state, cycles, tare.

Everything the ``rig`` node computes from a SAMPLE frame lives here, so it is unit-tested without
rclpy and the node stays a thin adapter (architecture.md, Layers):

* :class:`Calibration`: raw load counts -> thrust/lift [N] (per-axis scale and offset, 2x2
  cross-talk matrix), flap counts -> flap angle [rad], tachometer period -> frequency [Hz]
  (docs/rig-protocol.md section 6).
* :class:`DeviceClock`: device time (uint32 microseconds, wrapping) -> node-clock nanoseconds,
  one offset per connection, stamps kept strictly increasing.
* :class:`FlapTracker`: flap rate, crank phase and cycle boundaries from the flap sensor and the
  tachometer.
* :class:`CycleTracker`: per-cycle means, amplitudes and the settled flag (CycleMetrics).
* :class:`HostTare`: host-side tare (averaging calibrated loads) for devices without device tare.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Final

from flapwing_rig.errors import ConfigError

__all__ = [
    'Calibration',
    'CycleResult',
    'CycleTracker',
    'DeviceClock',
    'FlapEstimate',
    'FlapTracker',
    'HostTare',
]

TWO_PI: Final = 2.0 * math.pi
_U32: Final = 1 << 32
_NS_PER_US: Final = 1000


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        msg = f'{name}={value!r} must be a finite number'
        raise ConfigError(msg)
    return float(value)


@dataclass(frozen=True)
class Calibration:
    """Host-side calibration of the raw SAMPLE channels (config/rig.yaml ``calibration.*``).

    ``[F_x, F_z] = M @ [s_x (c_x - o_x), s_z (c_z - o_z)]`` with ``M`` the row-major
    ``crosstalk_matrix``; when the device reports TARED its counts are already zeroed, so the
    offsets ``o`` are not subtracted (docs/rig-protocol.md section 6). The defaults invert the
    virtual rig's default sensor model exactly.

    Attributes:
        load_scale_n_per_count: ``(s_x, s_z)`` [N/count], non-zero.
        load_offset_counts: ``(o_x, o_z)`` zero-load readings [counts].
        crosstalk_matrix: ``M`` row-major ``(m_xx, m_xz, m_zx, m_zz)`` [-], invertible.
        flap_scale_rad_per_count: Flap sensor scale [rad/count], non-zero.
        flap_offset_counts: Flap sensor reading at gamma = 0 [counts].
        tach_pulses_per_cycle: Tachometer pulses per flapping cycle, 1..255.
    """

    load_scale_n_per_count: tuple[float, float] = (5.0e-6, 5.555555555555556e-6)
    load_offset_counts: tuple[float, float] = (12000.0, -8500.0)
    crosstalk_matrix: tuple[float, float, float, float] = (
        0.9994003597841296,
        -0.029982010793523885,
        0.01998800719568259,
        0.9994003597841296,
    )
    flap_scale_rad_per_count: float = TWO_PI / 16384.0
    flap_offset_counts: float = 40.0
    tach_pulses_per_cycle: int = 1

    def __post_init__(self) -> None:
        p = 'calibration'
        for name, size in (
            ('load_scale_n_per_count', 2),
            ('load_offset_counts', 2),
            ('crosstalk_matrix', 4),
        ):
            value = getattr(self, name)
            if not isinstance(value, tuple | list) or len(value) != size:
                msg = f'{p}.{name}={value!r} must be a list of {size} numbers'
                raise ConfigError(msg)
            object.__setattr__(
                self, name, tuple(_finite(f'{p}.{name}[{i}]', v) for i, v in enumerate(value))
            )
        if 0.0 in self.load_scale_n_per_count:
            msg = f'{p}.load_scale_n_per_count={self.load_scale_n_per_count!r} must be non-zero'
            raise ConfigError(msg)
        m = self.crosstalk_matrix
        if abs(m[0] * m[3] - m[1] * m[2]) < 1e-6:
            msg = f'{p}.crosstalk_matrix={m!r} is singular (determinant ~ 0)'
            raise ConfigError(msg)
        _finite(f'{p}.flap_scale_rad_per_count', self.flap_scale_rad_per_count)
        _finite(f'{p}.flap_offset_counts', self.flap_offset_counts)
        if self.flap_scale_rad_per_count == 0.0:
            msg = f'{p}.flap_scale_rad_per_count=0 must be non-zero'
            raise ConfigError(msg)
        ppc = self.tach_pulses_per_cycle
        if isinstance(ppc, bool) or not isinstance(ppc, int) or not 1 <= ppc <= 255:
            msg = f'{p}.tach_pulses_per_cycle={ppc!r} is not an integer in [1, 255]'
            raise ConfigError(msg)

    def loads(
        self, x_counts: float, z_counts: float, *, device_tared: bool
    ) -> tuple[float, float]:
        """Thrust and lift [N] from raw load counts.

        Args:
            x_counts: Load channel x (thrust axis) [counts].
            z_counts: Load channel z (lift axis) [counts].
            device_tared: The sample's status has TARED (the device subtracted its own offset).
        """
        sx, sz = self.load_scale_n_per_count
        if device_tared:
            ux, uz = sx * x_counts, sz * z_counts
        else:
            ox, oz = self.load_offset_counts
            ux, uz = sx * (x_counts - ox), sz * (z_counts - oz)
        m = self.crosstalk_matrix
        return m[0] * ux + m[1] * uz, m[2] * ux + m[3] * uz

    def flap_angle(self, counts: int) -> float:
        """Flap angle gamma [rad] (positive wing-up) from the flap sensor counts."""
        return self.flap_scale_rad_per_count * (counts - self.flap_offset_counts)

    def frequency(self, tach_period_us: int) -> float:
        """Flap frequency [Hz] from the tachometer period (0 when the period is 0: stopped)."""
        if tach_period_us <= 0:
            return 0.0
        return 1.0e6 / (tach_period_us * self.tach_pulses_per_cycle)


class DeviceClock:
    """Maps the device's sample clock onto the node clock.

    The device stamps every SAMPLE with ``device_time_us`` (uint32, wraps after 71.6 min). The
    clock unwraps it and adds one offset per connection, estimated from the first batch of
    samples: ``offset = arrival(newest sample) - device_time(newest sample)``, where the arrival
    is the node-clock time at which the reader thread received the newest bytes. Transport
    latency (USB/pty buffering, the device's batching) therefore makes stamps slightly late, by
    the latency of that first batch (a few ms); sample-to-sample spacing is exactly the device's.

    The offset is re-estimated (``resyncs`` counts it) only when

    * the device time jumps backwards (a device reboot): new offset, as on a new connection;
    * a stamp would lie more than ``resync_threshold_s`` *after* its arrival (impossible; the
      host clock stepped back or the device clock runs fast): the offset is lowered at once,
      as far as the stamps keep increasing at the device's spacing (when that is less than the
      threshold, nothing changes and no resync is counted);
    * the *smallest* lateness (arrival - stamp) over ``window_s`` of device time exceeds
      ``resync_threshold_s`` (the device clock runs slow, or the host clock stepped forward):
      the offset grows by that smallest lateness. Using the minimum over a window means that a
      late batch (a busy host) never moves the offset.

    Stamps never go backwards: an offset that would map the next sample at or before the last
    stamp is raised so that the stamps continue 1 ns after it.

    With ``settle_s`` > 0 the first offset of a connection is the *smallest* lateness over the
    first ``settle_s`` of device time rather than the first batch's: a link that starts behind
    (a backlog a busy host is still working off) would otherwise give an offset that is too
    late, and every later batch would resync as the backlog drains. Until then
    :meth:`map_batch` returns no stamps (the caller holds those samples back).

    Args:
        resync_threshold_s: Offset error tolerated before re-estimation [s].
        window_s: Device time over which the smallest lateness is taken [s].
        settle_s: Device time observed before the first offset of a connection [s].
    """

    def __init__(
        self, resync_threshold_s: float = 0.05, window_s: float = 1.0, settle_s: float = 0.0
    ) -> None:
        self._threshold_ns = round(resync_threshold_s * 1e9)
        self._window_us = round(window_s * 1e6)
        self._settle_us = round(settle_s * 1e6)
        self._settle_first_us: int | None = None
        self._settle_min_ns = 1 << 62
        self._offset_ns: int | None = None
        self._prev_us: int | None = None
        self._unwrapped_us = 0
        self._last_ns: int | None = None
        self._window_start_us = 0
        self._window_min_ns = 1 << 62
        self.resyncs = 0
        self.resyncs_early = 0  # of which: a stamp would have been after its arrival

    @property
    def synced(self) -> bool:
        """Whether an offset has been estimated on this connection."""
        return self._offset_ns is not None

    @property
    def offset_ns(self) -> int | None:
        """Current offset node time - device time [ns] (None before the first batch)."""
        return self._offset_ns

    def reset(self) -> None:
        """New connection (or device reboot): the next batch re-estimates the offset."""
        self._offset_ns = None
        self._prev_us = None
        self._settle_first_us = None
        self._settle_min_ns = 1 << 62

    def map_batch(self, times_us: list[int], arrival_ns: int) -> list[int]:
        """Map a batch of consecutive device times to node-clock stamps [ns].

        Args:
            times_us: ``device_time_us`` of the batch's samples, in stream order.
            arrival_ns: Node-clock time at which the newest sample of the batch arrived [ns].

        Returns:
            Strictly increasing stamps [ns], one per sample; empty while the first offset of
            a connection is settling (``settle_s``).
        """
        unwrapped: list[int] = []
        for t in times_us:
            prev = self._prev_us
            if prev is None:
                self._unwrapped_us = t
            else:
                step = (t - prev) % _U32
                if step >= _U32 // 2:  # device time went backwards: the device restarted
                    self._offset_ns = None
                    self._unwrapped_us = t
                else:
                    self._unwrapped_us += step
            self._prev_us = t
            unwrapped.append(self._unwrapped_us)
        if not unwrapped:
            return []
        newest = unwrapped[-1] * _NS_PER_US
        if self._offset_ns is None and self._settle_us > 0:
            if self._settle_first_us is None:
                self._settle_first_us = unwrapped[0]
            self._settle_min_ns = min(self._settle_min_ns, arrival_ns - newest)
            if unwrapped[-1] - self._settle_first_us < self._settle_us:
                return []
            self._set_offset(self._settle_min_ns, unwrapped[0])
            self._window_start_us = unwrapped[-1]
            self._window_min_ns = 1 << 62
        elif self._offset_ns is None:
            self._set_offset(arrival_ns - newest, unwrapped[0])
            self._window_start_us = unwrapped[-1]
            self._window_min_ns = 1 << 62
        else:
            lateness = arrival_ns - (self._offset_ns + newest)
            if lateness < -self._threshold_ns and self._lower_offset(
                arrival_ns - newest, unwrapped
            ):
                self.resyncs += 1
                self.resyncs_early += 1
            else:
                self._window_min_ns = min(self._window_min_ns, lateness)
                if unwrapped[-1] - self._window_start_us >= self._window_us:
                    if self._window_min_ns > self._threshold_ns:
                        self.resyncs += 1
                        self._offset_ns += self._window_min_ns
                    self._window_start_us = unwrapped[-1]
                    self._window_min_ns = 1 << 62
        off = self._offset_ns
        assert off is not None
        out = []
        last = self._last_ns if self._last_ns is not None else -(1 << 62)
        for u in unwrapped:
            ns = off + u * _NS_PER_US
            if ns <= last:
                ns = last + 1
            out.append(ns)
            last = ns
        self._last_ns = last
        return out

    def _lower_offset(self, target_ns: int, unwrapped: list[int]) -> bool:
        """Lower the offset toward ``target_ns`` as far as the stamps stay increasing.

        Within a connection the next stamp must follow the last one, so the offset can only
        drop by as much as the device time stepped beyond one sample period; lowering it by
        less than the threshold would only squeeze one stamp step (and count a bogus resync
        per batch while a host works off a backlog), so it is left alone then.

        Returns:
            Whether the offset was lowered.
        """
        old = self._offset_ns
        assert old is not None
        floor = old
        if self._last_ns is not None and len(unwrapped) > 1:
            period_ns = (unwrapped[1] - unwrapped[0]) * _NS_PER_US
            floor = self._last_ns + period_ns - unwrapped[0] * _NS_PER_US
        elif self._last_ns is not None:
            floor = self._last_ns + 1 - unwrapped[0] * _NS_PER_US
        new = max(target_ns, floor)
        if old - new <= self._threshold_ns:
            return False
        self._offset_ns = new
        return True

    def _set_offset(self, offset_ns: int, first_us: int) -> None:
        if self._last_ns is not None and offset_ns + first_us * _NS_PER_US <= self._last_ns:
            offset_ns = self._last_ns + 1 - first_us * _NS_PER_US
        self._offset_ns = offset_ns


@dataclass(frozen=True, slots=True)
class FlapEstimate:
    """Flap state at one sample.

    Attributes:
        angle_rad: Flap angle gamma [rad].
        rate_rad_s: d(gamma)/dt [rad/s] (difference over the rate window; NaN at start).
        phase_rad: Crank phase in [0, 2 pi) [rad], 0 at the tachometer pulse that starts a cycle.
        frequency_hz: Flap frequency from the tachometer [Hz].
        cycle_start: This sample completed a cycle (a new one starts here).
    """

    angle_rad: float
    rate_rad_s: float
    phase_rad: float
    frequency_hz: float
    cycle_start: bool


class FlapTracker:
    """Flap rate, crank phase and cycle boundaries from the flap sensor and the tachometer.

    A cycle boundary is every ``tach_pulses_per_cycle``-th tachometer pulse after the first pulse
    seen since :meth:`reset`. The phase interpolates between pulses with the device's period:
    ``phase = 2 pi (k + min(dt / T, 1)) / ppc + phase_offset`` with ``k`` the pulses since the
    cycle started, ``dt`` the device time since the last pulse (resolution one sample period) and
    ``T`` the period the device reports. On the virtual rig the pulse marks phase 0, the up-going
    crossing of the mean flap angle (``phase_offset_rad`` 0); on a bench, set the offset to the
    phase of the pulse.

    The flap rate is a difference over ``rate_window`` sample periods (a causal estimate delayed
    by ``rate_window / 2`` samples; with the 14-bit encoder at 2 kHz and a window of 4 its noise
    is about 0.2 rad/s against a peak rate of ~30 rad/s at 10 Hz).

    Args:
        calibration: Host calibration.
        phase_offset_rad: Phase of the cycle-start pulse [rad].
        rate_window: Samples spanned by the flap-rate difference (>= 1).
    """

    def __init__(
        self, calibration: Calibration, phase_offset_rad: float = 0.0, rate_window: int = 4
    ) -> None:
        if rate_window < 1:
            msg = f'rate_window={rate_window!r} must be >= 1'
            raise ConfigError(msg)
        self._cal = calibration
        self._ppc = calibration.tach_pulses_per_cycle
        self._offset = phase_offset_rad
        self._history: collections.deque[tuple[int, float]] = collections.deque(
            maxlen=rate_window + 1
        )
        self._prev_count: int | None = None
        self._pulse_in_cycle: int | None = None
        self._last_pulse_us: int | None = None

    def reset(self) -> None:
        """Forget the history (new connection): the next pulse starts a new cycle count."""
        self._history.clear()
        self._prev_count = None
        self._pulse_in_cycle = None
        self._last_pulse_us = None

    def update(
        self, device_us: int, flap_counts: int, tach_count: int, tach_period_us: int
    ) -> FlapEstimate:
        """Process one sample.

        Args:
            device_us: Unwrapped device time of the sample [µs] (or any monotonic µs clock).
            flap_counts: Raw flap sensor reading [counts].
            tach_count: Tachometer pulse counter (uint16, wraps).
            tach_period_us: Tachometer period reported by the device [µs] (0: stopped).
        """
        angle = self._cal.flap_angle(flap_counts)
        hist = self._history
        hist.append((device_us, angle))
        if len(hist) == hist.maxlen and device_us > hist[0][0]:
            rate = (angle - hist[0][1]) * 1e6 / (device_us - hist[0][0])
        else:
            rate = math.nan
        pulses = 0 if self._prev_count is None else (tach_count - self._prev_count) % 65536
        self._prev_count = tach_count
        cycle_start = False
        if pulses:
            self._last_pulse_us = device_us
            if self._pulse_in_cycle is None:
                self._pulse_in_cycle = 0
                cycle_start = True
            else:
                total = self._pulse_in_cycle + pulses
                cycle_start = total >= self._ppc
                self._pulse_in_cycle = total % self._ppc
        frequency = self._cal.frequency(tach_period_us)
        if self._pulse_in_cycle is None or self._last_pulse_us is None:
            phase = math.nan
        else:
            frac = 0.0
            if tach_period_us > 0:
                frac = min((device_us - self._last_pulse_us) / tach_period_us, 1.0)
            phase = (TWO_PI * (self._pulse_in_cycle + frac) / self._ppc + self._offset) % TWO_PI
        return FlapEstimate(angle, rate, phase, frequency, cycle_start)


@dataclass(frozen=True, slots=True)
class CycleResult:
    """Metrics of one measured flapping cycle (maps onto flapwing_msgs/CycleMetrics).

    Attributes:
        cycle_index: Index since the tracker's index was restarted (0 = first complete cycle).
        end_ns: Stamp of the cycle's last sample [ns].
        start_ns: Stamp of the cycle's first sample [ns].
        samples: Samples in the cycle.
        frequency_hz: Mean tachometer frequency over the cycle [Hz].
        mean_thrust_n: Cycle mean of F_X [N].
        mean_lift_n: Cycle mean of F_Z [N].
        thrust_amplitude_n: (max - min) / 2 of F_X [N].
        lift_amplitude_n: (max - min) / 2 of F_Z [N].
        mean_mechanical_power_w: Cycle mean of the estimated mechanical power [W] (NaN if not
            estimated).
        mean_electrical_power_w: Cycle mean of V * I [W].
        settled: Cycle-to-cycle changes of frequency and mean thrust are within tolerance and
            the set-point was not ramping.
    """

    cycle_index: int
    end_ns: int
    start_ns: int
    samples: int
    frequency_hz: float
    mean_thrust_n: float
    mean_lift_n: float
    thrust_amplitude_n: float
    lift_amplitude_n: float
    mean_mechanical_power_w: float
    mean_electrical_power_w: float
    settled: bool


class CycleTracker:
    """Accumulates samples between cycle boundaries and yields one :class:`CycleResult` per cycle.

    A cycle is *settled* when the previous cycle exists and, compared with it, the mean frequency
    changed by at most ``settle_rel_tol`` (relative), the mean thrust by at most
    ``settle_abs_tol_n + settle_rel_tol * |mean thrust| + 2 * thrust amplitude / samples``, the
    frequency is positive and no sample of the cycle had the device's RAMPING flag. The last
    term is the resolution of a cycle cut at tachometer pulses: a boundary known to one sample
    moves the cycle mean by up to (x - mean) / samples, and a motor whose speed wobbles by one
    sample per cycle moves it so every cycle. It matters where the inertial thrust amplitude
    dwarfs the mean: at 8 Hz on the bench vehicle, 7 N amplitude over 250 samples is 28 mN
    against a mean near 0 (seen on the emulated chip, whose speed loop wobbles by a sample).

    Args:
        settle_rel_tol: Relative tolerance of the settling test [-].
        settle_abs_tol_n: Absolute thrust tolerance of the settling test [N].
        min_samples: Cycles with fewer samples are discarded (tachometer glitches).
    """

    def __init__(
        self, settle_rel_tol: float = 0.02, settle_abs_tol_n: float = 0.005, min_samples: int = 4
    ) -> None:
        self._rel = settle_rel_tol
        self._abs = settle_abs_tol_n
        self._min_samples = min_samples
        self._index = 0
        self._prev: CycleResult | None = None
        self._open = False
        self._clear()

    @property
    def completed(self) -> int:
        """Cycles completed since the index was restarted."""
        return self._index

    def _clear(self) -> None:
        self._n = 0
        self._start_ns = 0
        self._end_ns = 0
        self._sum_f = 0.0
        self._sum_x = 0.0
        self._sum_z = 0.0
        self._min_x = self._min_z = math.inf
        self._max_x = self._max_z = -math.inf
        self._sum_pm = 0.0
        self._sum_pe = 0.0
        self._ramping = False

    def reset(self) -> None:
        """Drop the partial cycle and the settling reference (new connection); keep the index."""
        self._open = False
        self._prev = None
        self._clear()

    def restart_index(self) -> None:
        """Restart the cycle index at 0 (on activation) and drop the partial cycle."""
        self.reset()
        self._index = 0

    def update(
        self,
        stamp_ns: int,
        cycle_start: bool,
        thrust_n: float,
        lift_n: float,
        frequency_hz: float,
        mechanical_power_w: float,
        electrical_power_w: float,
        ramping: bool,
    ) -> CycleResult | None:
        """Add one sample; returns the finished cycle when this sample starts a new one."""
        result = None
        if cycle_start:
            if self._open and self._n >= self._min_samples:
                result = self._finish()
            self._open = True
            self._clear()
        if not self._open:
            return result
        if self._n == 0:
            self._start_ns = stamp_ns
        self._end_ns = stamp_ns
        self._n += 1
        self._sum_f += frequency_hz
        self._sum_x += thrust_n
        self._sum_z += lift_n
        self._min_x = min(self._min_x, thrust_n)
        self._max_x = max(self._max_x, thrust_n)
        self._min_z = min(self._min_z, lift_n)
        self._max_z = max(self._max_z, lift_n)
        self._sum_pm += mechanical_power_w
        self._sum_pe += electrical_power_w
        self._ramping = self._ramping or ramping
        return result

    def _finish(self) -> CycleResult:
        n = self._n
        f = self._sum_f / n
        thrust = self._sum_x / n
        prev = self._prev
        settled = (
            prev is not None
            and not self._ramping
            and f > 0.0
            and abs(f - prev.frequency_hz) <= self._rel * f
            and abs(thrust - prev.mean_thrust_n)
            <= self._abs + self._rel * abs(thrust) + (self._max_x - self._min_x) / n
        )
        result = CycleResult(
            cycle_index=self._index,
            end_ns=self._end_ns,
            start_ns=self._start_ns,
            samples=n,
            frequency_hz=f,
            mean_thrust_n=thrust,
            mean_lift_n=self._sum_z / n,
            thrust_amplitude_n=(self._max_x - self._min_x) / 2.0,
            lift_amplitude_n=(self._max_z - self._min_z) / 2.0,
            mean_mechanical_power_w=self._sum_pm / n,
            mean_electrical_power_w=self._sum_pe / n,
            settled=settled,
        )
        self._index += 1
        self._prev = result
        return result


class HostTare:
    """Host-side tare: average ``samples`` calibrated loads, then subtract that mean.

    Used when the device has no tare capability (or ``tare.mode: host``). After a device tare the
    host offsets are cleared (:meth:`clear`): the device already subtracts its own.

    Args:
        samples: Samples to average per tare (>= 1).
    """

    def __init__(self, samples: int) -> None:
        self.samples = max(1, samples)
        self.offset_n: tuple[float, float] = (0.0, 0.0)
        self._left = 0
        self._sum = [0.0, 0.0]

    @property
    def active(self) -> bool:
        """Whether a tare is averaging."""
        return self._left > 0

    def start(self) -> None:
        """Begin averaging the next ``samples`` samples."""
        self._left = self.samples
        self._sum = [0.0, 0.0]

    def cancel(self) -> None:
        """Abandon a running tare (offsets unchanged)."""
        self._left = 0

    def clear(self) -> None:
        """Forget the host offsets."""
        self.offset_n = (0.0, 0.0)
        self._left = 0

    def apply(self, thrust_n: float, lift_n: float) -> tuple[float, float]:
        """Subtract the host offsets (and feed a running tare with the un-tared loads).

        Returns:
            Tared thrust and lift [N].
        """
        if self._left > 0:
            self._sum[0] += thrust_n
            self._sum[1] += lift_n
            self._left -= 1
            if self._left == 0:
                self.offset_n = (self._sum[0] / self.samples, self._sum[1] / self.samples)
        ox, oz = self.offset_n
        return thrust_n - ox, lift_n - oz
