# Reference vehicle of Pourtakdoust & Aliabadi (2012), Scientia Iranica B 19(3) 472-482.
# Values from the paper's Table 1 (constructed FMAV) and Table 2 (simulated FMAV); notation and
# corrections in docs/model.md. SI units; angles in degrees only where the key ends in _deg.
# Load with flapwing_sim.core.load_params(path, overrides); every key is validated against
# flapwing_sim.core.PARAM_SPECS (names, units, ranges).

vehicle:
  half_span: 0.5            # b/2 [m]: Table 2 (50 cm); Table 1 b = 100 cm
  root_chord: 0.20          # [m]: Table 2 (C_Root = 20 cm)
  tip_chord: 0.08           # [m]: linear taper giving the mean chord 14 cm (Tables 1-2) and S = 0.14 m^2 (both wings, Table 1)
  planform: tapered         # tapered | constant (constant uses root_chord)
  areal_density: 0.2        # rho_w [kg/m^2]: Tables 1-2; m' = rho_w c, I_Y = rho_w c^3/3 (model.md)
  torsional_stiffness: 0.0025   # GJ [N m^2]: Table 1 (25 N cm^2), Table 2
  cg_fraction: 0.5          # x_cg / c: Table 1 (X_CG = C/2), Table 2 (x = c/2)
  ac_fraction: 0.25         # x_ac / c: quarter chord, Eq. 8 (c/4)
  friction_power: 0.0       # [W]: optional add-on; the paper estimates 4.8 W for its vehicle (Section 6)
  mechanism_efficiency: 1.0 # [-]: optional add-on (Section 4)

aero:
  cl_max: 1.2               # Eq. 4, Tables 1-2
  cd_max: 2.0               # Eq. 4, Tables 1-2

kinematics:
  profile: harmonic         # Eq. 5 (true second derivative, model.md "Kinematics")
  frequency: 5.0            # f [Hz]: Table 2 (simulated case); Table 1 range 0-10 Hz
  stroke_up_deg: 30.0       # gamma_up [deg]: Table 1
  stroke_down_deg: -30.0    # gamma_down [deg], signed: Table 1 (30 deg below); course Gamma = 60 deg (Table 2)
  initial_tip_twist_deg: 0.0  # phi_max of phi(y,0) = (2y/b) phi_max (Eq. 15)

flight:
  forward_speed: 4.0        # U [m/s]: inside Table 1's 2-8 m/s; the bench value was tuned (Section 7), not printed
  descent_speed: 0.0        # w [m/s], positive down (Eq. 2); level flight / bench
  air_density: 1.2          # rho_air [kg/m^3]: Table 1

numerics:                   # chosen by the convergence study (docs/validation.md)
  span_nodes: 9             # Gauss-Lobatto-Legendre nodes, root and tip included
  span_scheme: gll          # gll (spectral) | uniform (2nd-order finite differences)
  steps_per_cycle: 32       # raised automatically where the explicit strip terms need it
  max_cycles: 200           # the printed set has a long chaotic transient (~50-150 cycles)
  min_cycles: 3
  settle_tolerance: 1.0e-3
  settle_cycles: 3
  still_period: 1.0         # [s] cycle length used when frequency = 0
