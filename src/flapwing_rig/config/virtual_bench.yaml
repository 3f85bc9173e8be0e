# The virtual bench's truth: the wing the virtual rig emulates and the bench it measures it with.
#
# Read ONLY by the virtual rig (flapwing_rig.devices.virtual_bench: the in-process generator, the
# virtual device through device.virtual.bench_file, scripts/demo.py --bench FILE). The simulator
# and the estimator never read it: they start from the model prior (bench_vehicle.yaml), as they
# would on a real bench, and the identification has to recover these values.
#
# A file given with --bench FILE needs only the keys it changes; every key left out takes the
# value below. Wing keys are the model YAML keys (flapwing_sim/config/bench_vehicle.yaml,
# reference_vehicle.yaml); SI units; angles in degrees only where the key ends in _deg.

vehicle:
  torsional_stiffness: 0.05   # GJ [N m^2]: the bench vehicle's effective value
aero: {}                      # as bench_vehicle.yaml
kinematics: {}                # the rig sets the frequency; stroke from bench_vehicle.yaml
flight:
  forward_speed: 2.75         # U [m/s]: the effective induced-flow speed of the stand
numerics:
  steps_per_cycle: 256        # resolution of the emulated physics (model steps = table phases)

bench:
  delay_s: 0.004              # [s] load channels lag the crank phase (amplifier, transport)
  backlash_fraction: 0.3      # [-] downstroke thrust gap / peak thrust (paper Fig. 17)
  natural_frequency_hz: 120.0 # [Hz] load cell on its mount, second order
  damping_ratio: 0.4          # [-] load cell on its mount
  gain_x: 1.0                 # [-] true / calibrated sensitivity, thrust channel
  gain_z: 1.0                 # [-] true / calibrated sensitivity, lift channel
  offset_x_n: 0.0             # [N] zero shift of the thrust channel beyond the calibration
  offset_z_n: 0.0             # [N] zero shift of the lift channel beyond the calibration
  drift_x_n_per_s: 1.0e-4     # [N/s] linear drift, thrust channel (20 counts/s)
  drift_z_n_per_s: -8.3e-5    # [N/s] linear drift, lift channel (-15 counts/s)
  random_walk_n_per_sqrt_s: 1.5e-4  # [N/sqrt(s)] offset random walk (both channels)
  noise_x_n: 0.002            # [N] white noise, thrust channel (standard deviation)
  noise_z_n: 0.002            # [N] white noise, lift channel
  crosstalk_xz: 0.03          # [-] fraction of lift on the thrust channel (rig.yaml decouples it)
  crosstalk_zx: -0.02         # [-] fraction of thrust on the lift channel
  mechanism_efficiency: 0.8   # [-] wing power / shaft power (paper Sec. 6)
  friction_power_w: 4.8       # [W] frictional power while flapping (paper Sec. 6)
  friction_onset_hz: 0.5      # [Hz] frequency scale of the friction build-up
