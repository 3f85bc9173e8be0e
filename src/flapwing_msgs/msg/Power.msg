# Power into the flapping mechanism and wings. NaN marks a quantity that is not measured or
# not modelled by the publisher (the simulator has no electrical side; a rig without a current
# sensor has no electrical power).

std_msgs/Header header

float64 mechanical               # [W] mechanical power delivered to both wings (positive: mechanism does work)
float64 electrical               # [W] electrical input power to the motor (voltage * current)
float64 voltage                  # [V] motor terminal voltage
float64 current                  # [A] motor current
