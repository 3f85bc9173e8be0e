# Set-point of a morphing (variable-stiffness) wing, published by the morphing node on
# morphing/stiffness once per update while it follows a flapping frequency. GJ is the torsional
# stiffness of the wing about its leading-edge spar (docs/model.md); the schedule is GJ*(f) from
# the `schedule` tool.

std_msgs/Header header           # stamp: when the set-point was computed (node clock)

float64 frequency                # [Hz] flapping frequency followed (rig/flap_state or sim/cycle)
float64 scheduled_stiffness      # [N m^2] GJ*(frequency) looked up in the schedule
float64 commanded_stiffness      # [N m^2] GJ last accepted by the simulator (moves toward the
                                 #   scheduled value at most at max_rate)
float64 max_rate                 # [N m^2/s] rate limit in force
bool rate_limited                # true while the commanded value still moves toward the scheduled one
