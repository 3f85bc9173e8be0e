# Parameters of the estimator node (ros2 run flapwing_sim estimator --ros-args --params-file THIS).
# `/**` applies to the node under any name and namespace. `ros2 param describe` shows each
# parameter's description, unit and range. Floats must be written as floats (2.0, not 2): ROS
# parameters are typed. params_file, buffer_samples, step_buffer_samples and diagnostics_period are
# read at start only.
/**:
  ros__parameters:
    window_cycles: 10             # [cycles] one estimator/report per window of this many cycles
    estimate_shift: true          # estimate the bench time shift per window (cross-correlation)
    fixed_shift: 0.0              # [s] bench delay removed when estimate_shift is false
    frequency_source: auto        # rig | sim | auto (rig/flap_state while it publishes, else sim/twist)
    buffer_samples: 32768         # [samples] ring buffer per stream (> (window_cycles + 2) cycles)
    trim_enabled: true            # identify wing + bench over the settled steps so far (worker process)
    step_buffer_samples: 262144   # [samples] per bench stream for the step being measured (read at start)
    step_rel_tol: 0.02            # [-] a step's steady part: frequency within max(rel_tol f, abs_tol) (validate's)
    step_abs_tol: 0.05            # [Hz] absolute floor of that tolerance (validate's)
    step_skip_cycles: 3.0         # [cycles] settling cycles dropped at a step's start (validate's)
    step_min_cycles: 5.0          # [cycles] fewest cycles a steady part keeps to be fitted (validate's)
    trim_duty_cycle: 1.0          # [-] largest share of wall time the fits take (paused between)
    push_trim: false              # set the simulator's flight.forward_speed to each reliable fit
    simulator_node: simulator     # node whose parameter push_trim sets (relative to this namespace)
    params_file: ''               # model YAML used by the fits ('' = reference vehicle)
    stale_timeout: 2.0            # [s] a stream silent this long is reported in /diagnostics
    diagnostics_period: 1.0       # [s] period of /diagnostics
