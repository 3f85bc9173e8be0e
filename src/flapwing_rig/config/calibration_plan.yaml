# Default calibration plan of `ros2 run flapwing_rig calibrate --plan FILE` (docs/bench-hardware.md).
#
# Sized for the bench of docs/bench-hardware.md: a 200 g thrust cell (x) and a 2 kg lift cell (z);
# the largest load per axis is the calibrated full scale that residuals are quoted in.
# A point is {axis: x|+x|-x|z|+z|-z, value, unit: g|kg|N, dwell_s}, {force: [x, z], unit,
# dwell_s} (a combined load) or {axis: zero, dwell_s} (unload everything). Masses use
# local_g_m_s2 (replace it with your site's value: it scales every force). Returns to zero let
# the fit separate the load cell's drift from the loads; repeated loads (descending) give the
# hysteresis figure. dwell_s is the averaging time once the counts have settled.
local_g_m_s2: 9.80665   # standard gravity; e.g. 9.8128 in Hamburg
zero_dwell_s: 3.0       # the zero step: offsets and noise
dwell_s: 1.5            # default averaging time per point [s]
points:
  - {axis: x, value: 20, unit: g}
  - {axis: x, value: 50, unit: g}
  - {axis: zero}
  - {axis: z, value: 200, unit: g}
  - {axis: z, value: 500, unit: g}
  - {axis: zero}
  - {force: [50, 500], unit: g}      # combined: superposition
  - {axis: z, value: 200, unit: g}   # descending repeats: hysteresis
  - {axis: x, value: 20, unit: g}
  - {axis: zero}
flap:                   # the wing held at its two stroke stops (paper Table 1: +-30 deg)
  up_deg: 30.0
  down_deg: -30.0
  dwell_s: 1.0
motor:                  # the motor runs: steady frequency at each voltage (feed-forward map)
  voltages_v: [3.0, 5.0, 7.0]   # 2.5-7.5 Hz on the nominal map; 9 V (10 Hz) tripped the rig's
                                 # 20 N over-force limit on the virtual bench vehicle
  settle_s: 2.5
  dwell_s: 2.0
