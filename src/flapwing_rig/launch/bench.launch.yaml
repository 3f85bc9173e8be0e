# The bench graph of `make demo` (scripts/demo.py builds its graph from this file):
# the live view, the virtual rig (or the rig firmware on an emulated chip) behind a pseudo-
# terminal, the rig node on that serial device, the simulator following the rig, the
# estimator, the recorder, and optionally the morphing node and the frequency programme.
#
#   ros2 launch flapwing_rig bench.launch.yaml                       # until Ctrl-C
#   ros2 launch flapwing_rig bench.launch.yaml programme:=true bag:=runs/today
#   ros2 launch flapwing_rig bench.launch.yaml --show-args
#
# ROS 2 launch YAML frontend format (launch / launch_ros, Jazzy). In the wheel-only install
# `ros2 launch` is the project's runner (flapwing_rig.launch_file: supervision, the rig stopped
# first, respawn); on a PC with ROS 2 from apt the same file is for the real `ros2 launch`.
launch:
  - arg: {name: namespace, default: /flapwing, description: ROS namespace of every node}
  - arg:
      name: bench_file
      default: $(find-pkg-share flapwing_rig)/config/virtual_bench.yaml
      description: virtual bench truth file (layout of config/virtual_bench.yaml)
  - arg:
      name: rig_source
      default: --bench $(var bench_file)
      description: "what the virtual rig plays: '--bench FILE' or '--load-model core:FILE.yaml|harmonic'"
  - arg: {name: tty, default: /tmp/flapwing-rig.tty, description: stable link to the device pty}
  - arg: {name: bag, default: '', description: "recorder output folder ('' = rosbag2_<time> in the cwd)"}
  - arg: {name: compression, default: none, description: recorder chunk compression (none | zstd)}
  - arg: {name: use_mcu, default: 'false', description: the rig firmware on an emulated ATmega2560 (simavr)}
  - arg: {name: mcu_events, default: /tmp/flapwing-emulated_mcu.jsonl, description: emulated chip event log}
  - arg: {name: mcu_realtime_priority, default: '20', description: SCHED_FIFO priority of the emulated chip}
  - arg: {name: mcu_nice, default: '-10', description: niceness of the emulated chip where FIFO is refused}
  - arg: {name: rig_nice, default: '0', description: niceness of the rig node (-5 beside the emulated chip)}
  - arg: {name: sample_queue_depth, default: '1024', description: rig sample topics KEEP_LAST depth}
  - arg: {name: rig_decimation, default: '1', description: rig/wrench block means of N samples}
  - arg: {name: watchdog_s, default: '0.5', description: "node and device watchdogs [s] (0.2 on the bench; 0.5 on a shared VM)"}
  - arg: {name: forward_speed, default: '4.0', description: "simulator's prior forward speed [m/s]"}
  - arg:
      name: vehicle_file
      default: $(find-pkg-share flapwing_sim)/config/bench_vehicle.yaml
      description: effective parameter set of the bench (simulator and estimator)
  - arg: {name: live_port, default: '8765', description: Foxglove WebSocket port on 127.0.0.1}
  - arg: {name: live_http_port, default: '8766', description: bench page HTTP port on 127.0.0.1}
  - arg: {name: morphing, default: 'false', description: run the morphing node (stiffness schedule)}
  - arg: {name: schedule_file, default: schedule.yaml, description: "morphing: the schedule (schedule tool)"}
  - arg: {name: morphing_rate, default: '0.02', description: "morphing actuator rate limit [N m^2/s]"}
  - arg: {name: programme, default: 'false', description: run the freq_sweep programme (its end ends the run)}
  - arg: {name: frequencies, default: '2,3,4,5,6,7,8', description: "programme steps [Hz]"}
  - arg: {name: dwell_cycles, default: '12', description: settled cycles per step}
  - arg: {name: sweep_json, default: /tmp/flapwing-sweep.json, description: programme results (JSON)}
  - arg: {name: respawn, default: 'false', description: restart a crashed simulator/estimator/recorder/live}
  - arg: {name: rig_respawn, default: 'false', description: "restart a crashed rig node (after >= 1 s: the device watchdog has stopped the motor; it comes back disarmed)"}

  - push_ros_namespace: {namespace: $(var namespace)}

  # First: its start-up (imports, message definitions) is over before the rig streams.
  - node:
      pkg: flapwing_rig
      exec: live
      name: live
      respawn: $(var respawn)
      respawn_delay: 1.0
      param:
        - from: $(find-pkg-share flapwing_rig)/config/live.yaml
        - {name: port, value: $(var live_port)}
        - {name: http_port, value: $(var live_http_port)}

  - executable:
      cmd: $(find-pkg-prefix flapwing_rig)/lib/flapwing_rig/virtual_rig
      name: virtual_rig
      args: --link $(var tty) $(var rig_source) --seed 7 --watchdog $(var watchdog_s)
      unless: $(var use_mcu)

  # The emulated chip stands in for a microcontroller with a core of its own (SCHED_FIFO, or
  # a negative niceness where that is refused; scripts/demo.py says why).
  - executable:
      cmd: $(find-pkg-prefix flapwing_rig)/lib/flapwing_rig/emulated_mcu
      name: emulated_mcu
      args: >-
        --link $(var tty) $(var rig_source) --seed 7 --events $(var mcu_events)
        --realtime-priority $(var mcu_realtime_priority)
      launch-prefix: nice -n $(var mcu_nice)
      if: $(var use_mcu)

  - node:
      pkg: flapwing_rig
      exec: rig
      name: rig
      launch-prefix: nice -n $(var rig_nice)
      respawn: $(var rig_respawn)
      respawn_delay: 1.0
      param:
        - from: $(find-pkg-share flapwing_rig)/config/rig.yaml
        - {name: autostart, value: true}
        - {name: device.backend, value: serial}
        - {name: device.port, value: $(var tty)}
        - {name: watchdog_timeout_s, value: $(var watchdog_s)}
        - {name: publish_decimation, value: $(var rig_decimation)}
        - {name: sample_queue_depth, value: $(var sample_queue_depth)}

  # The bench vehicle's effective parameters; the forward (induced) speed is not known in
  # advance: it starts from the reference 4 m/s and the estimator trims it.
  - node:
      pkg: flapwing_sim
      exec: simulator
      name: simulator
      respawn: $(var respawn)
      respawn_delay: 1.0
      param:
        - from: $(find-pkg-share flapwing_sim)/config/simulator.yaml
        - {name: follow_rig, value: true}
        - {name: params_file, value: $(var vehicle_file)}
        - {name: flight.forward_speed, value: $(var forward_speed)}

  - node:
      pkg: flapwing_sim
      exec: estimator
      name: estimator
      respawn: $(var respawn)
      respawn_delay: 1.0
      param:
        - from: $(find-pkg-share flapwing_sim)/config/estimator.yaml
        - {name: params_file, value: $(var vehicle_file)}

  - node:
      pkg: flapwing_rig
      exec: recorder
      name: recorder
      respawn: $(var respawn)
      respawn_delay: 1.0
      param:
        - from: $(find-pkg-share flapwing_rig)/config/recorder.yaml
        - {name: output, value: $(var bag)}
        - {name: compression, value: $(var compression)}

  - node:
      pkg: flapwing_sim
      exec: morphing
      name: morphing
      if: $(var morphing)
      param:
        - {name: schedule_file, value: $(var schedule_file)}
        - {name: frequency_source, value: rig}
        - {name: max_rate, value: $(var morphing_rate)}

  - node:
      pkg: flapwing_rig
      exec: freq_sweep
      name: programme
      if: $(var programme)
      args: --frequencies $(var frequencies) --dwell-cycles $(var dwell_cycles) --json $(var sweep_json)
