# Defaults of the flapwing rig node (ROS 2 parameter file; `/**` applies to any node name).
#
#   ros2 run flapwing_rig rig --ros-args --params-file $(ros2 pkg prefix flapwing_rig)/share/flapwing_rig/config/rig.yaml
#
# Nested keys become dotted parameter names (device.backend, calibration.load_scale_n_per_count, ...).
# Units are in the key names. The device section is parsed by
# flapwing_rig.devices.DeviceConfig.from_mapping (see docs/rig-protocol.md for the wire protocol).
#
# The calibration below is the exact inverse of the virtual rig's default sensor model
# (flapwing_rig.devices.virtual_rig.SensorParams), so the virtual bench reads true loads; a test
# checks that. For a real bench, replace it with the values of your load-cell calibration.
/**:
  ros__parameters:
    device:
      backend: virtual            # serial | virtual | replay
      port: /dev/ttyUSB0          # serial: device path; replay: recorded byte stream file
      baud: 921600                # 2 kHz SAMPLE frames are 72 kB/s: a UART needs >= 921600 baud
      exclusive: true             # lock the port: two nodes must never drive one rig
      read_timeout_s: 0.005       # reader thread batching latency bound
      write_timeout_s: 0.05       # a command write never blocks a callback for longer
      queue_size: 8192            # frames buffered between reader thread and poll() (4 s at 2 kHz)
      handshake_timeout_s: 1.0    # configure fails if no HELLO arrives within this
      virtual:
        transport: pty            # pty (through pyserial, the serial code path) | socketpair
        batch_s: 0.004            # the rig thread writes its samples every 4 ms
        load_model: harmonic      # harmonic (analytic stand-in) | core (flapwing_sim model) | FILE.npz
        link_path: ''             # optional stable symlink to the pty slave
        seed: 0                   # -1: fresh entropy
        noise_scale: 1.0          # 0: noiseless
        firmware:
          sample_rate_hz: 2000
          watchdog_s: 0.2         # device-side watchdog (firmware contract)
          max_voltage_v: 12.0
          max_frequency_hz: 12.0
        faults:                   # all off; rates are probabilities, times in device seconds
          corrupt_rate: 0.0
          truncate_rate: 0.0
          drop_byte_rate: 0.0
          garbage_rate: 0.0
          disconnect_at_s: .inf
          stall_at_s: .inf
          saturate_at_s: .inf

    calibration:
      # F = M @ [scale_x * (counts_x - offset_x), scale_z * (counts_z - offset_z)]
      # x: thrust (body x, + forward), z: lift (body z, + up); M row-major, decouples cross-talk.
      load_scale_n_per_count: [5.0e-6, 5.555555555555556e-6]
      load_offset_counts: [12000.0, -8500.0]
      crosstalk_matrix: [0.9994003597841296, -0.029982010793523885, 0.01998800719568259, 0.9994003597841296]
      # flap angle = scale * (counts - offset); 14-bit absolute encoder on the wing hinge
      flap_scale_rad_per_count: 0.0003834951969714103
      flap_offset_counts: 40.0
      tach_pulses_per_cycle: 1      # one tachometer pulse per crank revolution = flap cycle

    limits:
      voltage_max_v: 9.0            # 10 Hz on the default motor map (paper Table 1: f 0-10 Hz)
      frequency_max_hz: 10.0
      ramp_rate_max_v_per_s: 20.0
      ramp_rate_max_hz_per_s: 10.0
      default_ramp_v_per_s: 5.0     # used when a MotorCommand has ramp_rate 0
      default_ramp_hz_per_s: 2.0
      over_force_n: 20.0            # |thrust| or |lift| above this stops the motor; the bench
                                    # vehicle peaks near 9.5 N lift at 8 Hz (model, docs/validation.md)

    watchdog_timeout_s: 0.2         # node-side: no motor command for this long stops the motor;
                                    # controllers re-send their command at >= 1/this (e.g. 20 Hz)
    heartbeat_period_s: 0.05        # node -> device heartbeats, well inside the device watchdog
    ack_timeout_s: 0.5              # a motor command the device does not ACK stops the motor
    ack_retries: 3                  # ... after this many re-sends (every ack_timeout_s / 4)
    link_timeout_s: 0.5             # no bytes from an open device for this long = device lost
    reconnect:
      backoff_initial_s: 0.1        # first reopen after a lost device; doubles per failure
      backoff_max_s: 2.0

    # Node (docs/rig-node.md)
    autostart: false                # configure + activate on start (unattended use)
    frame_id: base_link             # header.frame_id of rig/wrench, rig/flap_state, rig/power, rig/cycle
    poll_rate_hz: 100.0             # device queue drained this often (2 kHz: ~20 samples per poll)
    publish_decimation: 1           # rig/wrench: 1 = every sample (2 kHz); N = block means of N
    state_decimation: 4             # rig/flap_state and rig/power every N samples (500 Hz)
    sample_queue_depth: 1024        # reliable KEEP_LAST depth of the sample topics (0.5 s at 2 kHz)
    diagnostics_period_s: 1.0
    clock:
      resync_threshold_s: 0.05      # device->node time offset error tolerated before re-estimation
    flap:
      phase_offset_rad: 0.0         # crank phase at the cycle-start tachometer pulse
      rate_window_samples: 4        # flap rate = difference over this many samples
    cycle:
      settle_rel_tol: 0.02          # "settled": cycle-to-cycle change of f and mean thrust
      settle_abs_tol_n: 0.005
    tare:
      mode: auto                    # auto (device if capable) | device | host
      samples: 1000                 # 0.5 s at 2 kHz
      timeout_s: 3.0
    power:
      estimate_mechanical: false    # true: mechanical = efficiency * (V I - friction), else NaN
      friction_w: 4.8               # paper Sec. 6
      mechanism_efficiency: 0.8
