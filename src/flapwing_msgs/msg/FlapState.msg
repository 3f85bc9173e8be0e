# Measured (rig) state of the flapping mechanism.

std_msgs/Header header           # stamp: device sample time mapped onto the ROS clock

float64 flap_angle               # gamma [rad], positive wing-up (encoder/potentiometer)
float64 flap_rate                # d(gamma)/dt [rad/s]
float64 flap_phase               # crank phase [rad] in [0, 2 pi), 0 at the up-going zero crossing of gamma
float64 frequency                # [Hz] flapping frequency from the tachometer
float64 motor_voltage            # [V] motor terminal voltage
uint64 cycle_index               # number of completed flapping cycles since activation
