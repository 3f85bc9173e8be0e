# Effective ("bench") parameter set of the Pourtakdoust & Aliabadi (2012) vehicle: the printed
# set of reference_vehicle.yaml with the two inputs the paper does not pin down replaced by
# values found by a documented search (scripts/find_effective_params.py; docs/validation.md,
# "Effective parameter set"). The model equations are unchanged.
#
# Why: with the printed GJ = 25 N cm^2 (the bare leading-edge spar) the model wing
# over-feathers at 5 Hz, U = 4 m/s (tip twist 84 deg against a 64 deg tip inflow angle) and
# makes net drag (mean thrust -1.9 N) at every forward speed 3-8 m/s (no settled state below
# 3 m/s). The paper reports
# positive thrust rising quasi-linearly from 2 to 7 Hz (Fig. 8) and a 40 deg tip twist at
# 5 Hz (Fig. 9). This set gives, at 5 Hz: tip twist 39.0 deg, mid-span 31.1 deg, mean thrust
# +0.48 N, mean power +9.55 W; mean thrust positive and rising at every 0.5 Hz step 2-8 Hz,
# with a dead band below 2 Hz and saturation above 7 Hz (plateau 8-9 Hz, first torsional mode
# at 10 Hz); settled from rest within 9 cycles at every frequency 0.5-10 Hz.
# What it does not reproduce: the twist phase (144 deg instead of the paper's ~90-102 deg,
# i.e. aero:inertia ~0.7:1, not 4.5:1); see docs/validation.md.
#
# Used by the demo's virtual rig as "the real bench". Same keys as reference_vehicle.yaml;
# SI units; angles in degrees only where the key ends in _deg.

vehicle:
  half_span: 0.5            # b/2 [m]: Table 2 (as printed)
  root_chord: 0.20          # [m]: Table 2 (as printed)
  tip_chord: 0.08           # [m]: mean chord 14 cm, S = 0.14 m^2 (as printed)
  planform: tapered         # as printed
  areal_density: 0.2        # rho_w [kg/m^2]: Tables 1-2 (as printed; m = 28 g)
  torsional_stiffness: 0.05 # GJ [N m^2]: EFFECTIVE, 20x the printed bare-spar 0.0025 (Table 1).
                            # The ribbed, Mylar-skinned wing is stiffer in torsion than its
                            # leading-edge spar (model.md); value from the search, not measured.
  cg_fraction: 0.5          # x_cg / c: Table 1 (as printed). Moving it forward (<= 0.15) brings
                            # the phase towards the paper's but halves the tip twist (validation.md)
  ac_fraction: 0.25         # x_ac / c: quarter chord, Eq. 8 (as printed)
  friction_power: 0.0       # [W]: optional add-on (paper: 4.8 W); off, as in the reference set
  mechanism_efficiency: 1.0 # [-]: optional add-on; off

aero:
  cl_max: 1.2               # Eq. 4, Tables 1-2 (as printed)
  cd_max: 2.0               # Eq. 4, Tables 1-2 (as printed)

kinematics:
  profile: harmonic         # Eq. 5 (true second derivative)
  frequency: 5.0            # f [Hz]: Table 2 (the rig changes it)
  stroke_up_deg: 30.0       # gamma_up [deg]: Table 1
  stroke_down_deg: -30.0    # gamma_down [deg], signed: Table 1
  initial_tip_twist_deg: 0.0  # phi_max of phi(y,0) = (2y/b) phi_max (Eq. 15)

flight:
  forward_speed: 2.75       # U [m/s]: EFFECTIVE (reference set: 4.0). The paper tuned U on the
                            # bench (Section 7); 2.75 m/s is the search's best in Table 1's 2-8.
  descent_speed: 0.0        # w [m/s], positive down; bench
  air_density: 1.2          # rho_air [kg/m^3]: Table 1

numerics:                   # as reference_vehicle.yaml (convergence table in docs/validation.md:
  span_nodes: 9             #  mean thrust within 0.13 % of the converged value at 5 Hz)
  span_scheme: gll
  steps_per_cycle: 32
  max_cycles: 200
  min_cycles: 3
  settle_tolerance: 1.0e-3
  settle_cycles: 3
  still_period: 1.0         # [s] cycle length used when frequency = 0
