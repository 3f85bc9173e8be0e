# Command to the flapping motor (rig/motor_command). The rig node validates every command
# against its configured limits and rejects (does not apply) a command that exceeds them.
#
# Refresh contract: a running motor is stopped by the rig node's watchdog when no command
# arrives for watchdog_timeout_s (default 0.2 s), so a controller re-sends its current command
# at least every watchdog_timeout_s (e.g. at 20 Hz). An identical command only refreshes the
# watchdog.
#
# Arming: the rig starts DISARMED. A new rig node process, a node that was just activated, and a
# rig that stopped the motor without a STOP command (its watchdog, a trip such as over-force,
# no_ack or a device stall, rig/stop, a lost, reconnected or restarted device, deactivation)
# are disarmed: every non-STOP command is then refused (reason "disarmed"), whatever its value.
# A STOP command arms the rig; the next VOLTAGE/FREQUENCY command starts the motor. So a
# controller starts with STOP, and must send STOP again after the rig stopped by itself: a
# controller that keeps streaming its last set-point never restarts the motor, across node
# restarts too. The rig never resumes the motor on its own.

uint8 STOP=0                     # stop the motor (value and ramp_rate ignored)
uint8 VOLTAGE=1                  # value is the motor voltage set-point [V]
uint8 FREQUENCY=2                # value is the flapping-frequency set-point [Hz] (closed loop on the tachometer)

std_msgs/Header header
uint8 mode                       # one of STOP, VOLTAGE, FREQUENCY
float64 value                    # set-point [V] or [Hz], per mode
float64 ramp_rate                # [V/s] or [Hz/s] per mode; 0 = the rig's default ramp
