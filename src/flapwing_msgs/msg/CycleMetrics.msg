# Metrics of one completed flapping cycle (vehicle totals: both wings). Published once per cycle
# by the simulator (sim/cycle) and the rig (rig/cycle). Dimensionless groups follow the paper's
# Table 3 (docs/model.md): C_F = mean(F_X) / (rho U_ref^2 S); eta_P = mean(F_X) U_ref / mean(P);
# f_R = f b Gamma / U_ref; k_W = GJ / (m f^2 S^1.5). They are NaN where undefined (U_ref = 0, or
# stiffness unknown on the rig).

std_msgs/Header header           # stamp: end of the cycle

uint64 cycle_index               # index of this cycle since start (0 = first complete cycle)
float64 frequency                # [Hz] mean flapping frequency over the cycle
float64 mean_thrust              # [N] cycle mean of F_X (thrust, +forward)
float64 mean_lift                # [N] cycle mean of F_Z (lift, +up)
float64 thrust_amplitude         # [N] (max - min) / 2 of F_X over the cycle
float64 lift_amplitude           # [N] (max - min) / 2 of F_Z over the cycle
float64 mean_power               # [W] cycle mean of the mechanical power (NaN if not available)
float64 propulsive_efficiency    # eta_P [-]
float64 thrust_coefficient       # C_F [-]
float64 reduced_frequency        # f_R [-]
float64 stiffness_parameter      # k_W [-]
float64 tip_twist_amplitude      # [rad] (max - min) / 2 of the tip twist (NaN on the rig)
bool settled                     # true once cycle-to-cycle changes are below the settling tolerance
