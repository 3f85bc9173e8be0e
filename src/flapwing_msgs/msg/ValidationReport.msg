# Comparison of simulated and measured loads over one window (estimator/report).
# Thrust is F_X (+forward), lift F_Z (+up), vehicle totals. The measured signal is aligned to the
# simulated one by stamps and then by the estimated time shift (measured time + time_shift).

std_msgs/Header header           # stamp: end of the window

builtin_interfaces/Time window_start
builtin_interfaces/Time window_end
uint32 samples                   # number of aligned sample pairs in the window
uint32 cycles                    # number of flapping cycles in the window
float64 frequency                # [Hz] mean measured flapping frequency in the window
float64 time_shift               # [s] shift added to measured stamps to best match the simulation

float64 thrust_rmse              # [N]
float64 lift_rmse                # [N]
float64 thrust_nrmse             # [-] RMSE normalised by the measured signal's range (max - min)
float64 lift_nrmse               # [-]
float64 thrust_correlation       # [-] Pearson correlation after alignment
float64 lift_correlation         # [-]
float64 mean_thrust_measured     # [N]
float64 mean_thrust_simulated    # [N]

float64 trimmed_forward_speed    # [m/s] forward (induced) speed fitted to the measurement; NaN if not trimmed
float64 trimmed_forward_speed_std  # [m/s] one-sigma uncertainty of the fit; NaN if not trimmed
string status                    # human-readable summary, e.g. "ok", "insufficient overlap"
