# Defaults of the flapwing `live` node (Foxglove WebSocket server + bench page).
#
#   ros2 run flapwing_rig live --ros-args -r __ns:=/flapwing \
#       --params-file $(ros2 pkg prefix flapwing_rig)/share/flapwing_rig/config/live.yaml
#
# Both servers listen on this machine only unless `address` says otherwise (then the node warns:
# the STOP/TARE services become reachable from the network). STOP is not an emergency stop.
/**:
  ros__parameters:
    address: 127.0.0.1            # IP both servers bind to (0.0.0.0: every interface, warns)
    port: 8765                    # Foxglove WebSocket (ws://address:port), 0: any free port
    http_port: 8766               # bench page (http://address:http_port/), 0: any free port
    page_rate_hz: 25.0            # page batches per second [Hz] (the page redraws on each)
    page_sample_rate_hz: 400.0    # samples per second and topic kept for the page [Hz]
    message_backlog: 16384        # per-client outgoing queue [messages]; 1024 drops at 2 kHz
    poll_period_s: 0.01           # relayed messages are taken in batches every this [s]
    queue_depth: 4000             # KEEP_LAST depth of the relay subscriptions [messages] (2 s at 2 kHz)
    discovery_period_s: 1.0       # ROS graph polling for new topics [s]
    topic_regex: '.*'             # relay only topics matching this (Python re.search)
    rig_node: rig                 # rig node name: lifecycle state, rig/stop, rig/tare
    service_timeout_s: 2.0        # a STOP/TARE call through the server fails after this [s]
    # Who is served (docs/live.md "Who may connect"): requests must name a loopback host (or one
    # of allowed_hosts); WebSocket clients must come from the bench page's own origin
    # (http://<loopback name>:<http_port>) or one of allowed_origins. Others get 403, a log line
    # and a count on /diagnostics. E.g. the Foxglove web app: ['https://app.foxglove.dev'].
    allowed_origins: []           # extra origins (scheme://host[:port]) of WebSocket clients
    allowed_hosts: []             # extra host names (the bench PC's name if address is not loopback)
    allow_no_origin: true         # serve clients without Origin (programs; browsers always send one)
    diagnostics_period_s: 1.0     # /diagnostics status of the refusal counters [s]
    page_topics:                  # what the bench page shows (relative to the namespace)
      - sim/wrench
      - rig/wrench
      - rig/flap_state
      - rig/power
      - sim/power
      - sim/cycle
      - rig/cycle
      - estimator/report
      - /diagnostics
