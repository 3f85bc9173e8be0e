# Aeroelastic state of one wing (the other is its mirror image), sampled at one instant.
# Frames: gamma (flap angle) is about the body x axis (hinge on the body's longitudinal axis),
# positive wing-up; twist phi is about the leading-edge spar (the elastic axis), positive nose-up.
# Span stations y run from the root hinge (0) to the tip (half span), in metres.

std_msgs/Header header           # stamp: model time mapped onto the ROS clock; frame_id: body frame

float64 flap_angle               # gamma [rad], positive wing-up
float64 flap_rate                # d(gamma)/dt [rad/s]
float64 flap_frequency           # f [Hz] in force at this sample
float64 flap_phase               # crank phase theta in [0, 2 pi) [rad]; gamma = A sin(theta) + gamma_0

float64[] span_stations          # y [m], root to tip, same length as the arrays below
float64[] twist                  # phi(y) [rad], positive nose-up
float64[] twist_rate             # d(phi)/dt (y) [rad/s]
float64[] angle_of_attack        # alpha(y) [rad], effective strip angle of attack, in (-pi, pi]
