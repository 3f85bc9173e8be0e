# The rig node alone, for the real rig (docs/rig-node.md):
#
#   ros2 launch flapwing_rig rig.launch.yaml port:=/dev/ttyACM0 baud:=1000000
#   ros2 launch flapwing_rig rig.launch.yaml backend:=virtual          # no hardware
#
# ROS 2 launch YAML frontend format; bench.launch.yaml includes nothing from here (it runs the
# rig on the virtual device's pty), so this file is the one to copy for a bench PC. The rig is a
# lifecycle node: with autostart:=false drive it with `ros2 lifecycle set /flapwing/rig configure`.
launch:
  - arg: {name: namespace, default: /flapwing, description: ROS namespace of the rig node}
  - arg: {name: backend, default: serial, description: "device backend: serial | virtual | replay"}
  - arg: {name: port, default: /dev/ttyUSB0, description: serial device (or replay file)}
  - arg: {name: baud, default: '921600', description: serial baud rate}
  - arg: {name: autostart, default: 'true', description: configure and activate at start}
  - arg: {name: watchdog_s, default: '0.2', description: "node-side command watchdog [s]"}
  - arg:
      name: params_file
      default: $(find-pkg-share flapwing_rig)/config/rig.yaml
      description: rig parameter file (calibration, limits, device)
  - group:
      children:
        - push_ros_namespace: {namespace: $(var namespace)}
        - node:
            pkg: flapwing_rig
            exec: rig
            name: rig
            param:
              - from: $(var params_file)
              - {name: device.backend, value: $(var backend)}
              - {name: device.port, value: $(var port)}
              - {name: device.baud, value: $(var baud)}
              - {name: autostart, value: $(var autostart)}
              - {name: watchdog_timeout_s, value: $(var watchdog_s)}
