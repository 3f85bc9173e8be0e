# Parameters of the simulator node (ros2 run flapwing_sim simulator --ros-args --params-file THIS).
# `/**` applies to the node under any name and namespace. `ros2 param describe` shows each
# parameter's description, unit and range.
#
# Model parameters: every key of flapwing_sim.core.PARAM_SPECS under its dotted name, i.e. nested
# under its group below. They are commented out so that the defaults come from `params_file` (a
# model YAML such as reference_vehicle.yaml) or, without it, the paper's reference vehicle;
# a key uncommented here overrides both. Floats must be written as floats (10.0, not 10): ROS
# parameters are typed. Live-changeable: kinematics.frequency, flight.forward_speed,
# vehicle.torsional_stiffness, flight.descent_speed, flight.air_density; the rest are read-only.
/**:
  ros__parameters:
    samples_per_cycle: 64           # samples per flapping cycle on sim/twist, sim/wrench, sim/power
    real_time_factor: 1.0           # model s per clock s; 0 = as fast as subscribers keep up (offline)
    frame_id: base_link             # body frame of all published messages
    publish_interval_ms: 20.0       # [ms] shortest time between publishing wake-ups; 0 = every sample
    follow_rig: false               # track frequency and phase of rig/flap_state
    follow_phase_time_constant: 0.5 # [s] phase pull toward the measured flap phase
    follow_frequency_tolerance: 0.01  # [Hz] measured-frequency changes below this are ignored
    realtime_priority: 0            # 1-99: SCHED_FIFO node threads (needs CAP_SYS_NICE)
    params_file: ''                 # model YAML giving the model defaults ('' = reference vehicle)
    # vehicle:
    #   half_span: 0.5                  # Wing half span b/2 [m]
    #   root_chord: 0.2                 # Root chord [m]
    #   tip_chord: 0.08                 # Tip chord of the linear taper [m]
    #   planform: tapered               # tapered | constant (constant uses root_chord)
    #   areal_density: 0.2              # wing areal density rho_w [kg/m^2]
    #   torsional_stiffness: 0.0025     # torsional stiffness GJ [N m^2]
    #   cg_fraction: 0.5                # Section centre of gravity aft of the leading edge, x_cg/c
    #   ac_fraction: 0.25               # Aerodynamic centre aft of the leading edge, x_ac/c
    #   friction_power: 0.0             # mechanism friction power (input-power estimate) [W]
    #   mechanism_efficiency: 1.0       # Mechanism efficiency for the input-power estimate
    # aero:
    #   cl_max: 1.2                     # C_L = CL_max sin(2 alpha), Eq. 4
    #   cd_max: 2.0                     # C_D = CD_max (1 - cos 2 alpha)/2, Eq. 4
    # kinematics:
    #   profile: harmonic               # harmonic (Eq. 5)
    #   frequency: 5.0                  # Flapping frequency f [Hz]
    #   stroke_up_deg: 30.0             # Highest upstroke angle gamma_up [deg]
    #   stroke_down_deg: -30.0          # Lowest downstroke angle gamma_down, signed [deg]
    #   initial_tip_twist_deg: 0.0      # phi_max of phi(y, 0) = (2y/b) phi_max, Eq. 15 [deg]
    # flight:
    #   forward_speed: 4.0              # Forward speed U [m/s]
    #   descent_speed: 0.0              # Vehicle descent speed w, positive down [m/s]
    #   air_density: 1.2                # Air density rho_air [kg/m^3]
    # numerics:
    #   span_nodes: 9                   # Spanwise nodes including root and tip
    #   span_scheme: gll                # gll | uniform
    #   steps_per_cycle: 32             # Time steps per flapping cycle
    #   max_cycles: 200                 # Cycles after which a run stops even if not settled
    #   min_cycles: 3                   # Cycles always run before settling is accepted
    #   settle_tolerance: 0.001         # relative cycle-to-cycle settle tolerance
    #   settle_cycles: 3                # consecutive passing comparisons
    #   still_period: 1.0               # cycle length used when f = 0 [s]
