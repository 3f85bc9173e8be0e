# Command to the flapping motor (rig/motor_command). The rig node validates every command
# against its configured limits and rejects (does not apply) a command that exceeds them.

uint8 STOP=0                     # stop the motor (value and ramp_rate ignored)
uint8 VOLTAGE=1                  # value is the motor voltage set-point [V]
uint8 FREQUENCY=2                # value is the flapping-frequency set-point [Hz] (closed loop on the tachometer)

std_msgs/Header header
uint8 mode                       # one of STOP, VOLTAGE, FREQUENCY
float64 value                    # set-point [V] or [Hz], per mode
float64 ramp_rate                # [V/s] or [Hz/s] per mode; 0 = the rig's default ramp
