# Recorder defaults for the bench graph (ros2 run flapwing_rig recorder --ros-args
#   -r __ns:=/flapwing --params-file <this file>). Relative topic names resolve against the
# recorder's namespace (/flapwing in the bench graph); /diagnostics is absolute.
# Parameters are read once at start (read-only); see flapwing_rig/nodes/recorder.py.
/**:
  ros__parameters:
    topics:
      - sim/twist
      - sim/wrench
      - sim/power
      - sim/cycle
      - rig/wrench
      - rig/flap_state
      - rig/power
      - rig/cycle
      - rig/motor_command
      - estimator/report
      - /diagnostics
    namespace: ''            # record everything under this namespace as well ('' = off)
    regex: ''                # ... and every topic matching this Python regex ('' = off)
    exclude_regex: ''        # excluded from the namespace/regex matches
    output: ''               # bag directory; '' = rosbag2_YYYY_MM_DD-HH_MM_SS under the cwd
    storage: mcap            # mcap | sqlite3
    max_bag_size: 0          # [B] split a file at this size; 0 = off
    max_bag_duration_s: 300.0  # [s] split a file every 5 min of log time; 0 = off
    flush_interval_s: 1.0    # [s] forced flush; a crash loses at most ~this much (docs/bags.md)
    fsync: true              # also force each flush to the device (power loss)
    compression: none        # none | zstd (mcap only)
    discovery_period_s: 0.2  # [s] graph polling until every listed topic has a publisher
    queue_depth: 4000        # [messages] KEEP_LAST depth of every subscription (2 s at 2 kHz)
    max_cache_size: 104857600  # [B] bound of the queue to the writer thread (100 MiB)
    receive_batch_s: 0.002   # [s] pause after each callback: messages taken in batches (CPU)
    overwrite: false         # true: replace an existing output folder holding an old bag (only)
    reserve_bytes: 2097152   # [B] kept free, released when the disk fills to finalise the bag
