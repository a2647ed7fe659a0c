# The study's vehicle: a charge-sustaining post-transmission parallel hybrid
# (thesis Annex 1; ../shared/spec/MODEL.md section 1). Every key carries its unit;
# hevjax converts to SI once, on load (hevjax.load_vehicle).
name: scenic

chassis:
  mass_kg: 1930.0
  wheel_radius_m: 0.317
  wheel_inertia_kgm2: 1.1          # each of 4 wheels
  drag_area_m2: 0.835              # A_f * c_d
  rolling_coefficient: 0.0069      # f_r1, dimensionless
  rolling_coefficient_speed_s_per_m: 9.48e-5   # f_r2, 1/(m/s)
  brake_torque_limit_nm: -4000.0   # mechanical brakes at the wheels, <= 0

environment:
  air_density_kg_m3: 1.226
  gravity_m_s2: 9.81

fuel:
  density_kg_per_l: 0.745
  lhv_mj_per_kg: 42.23

transmission:
  gear_ratios: [3.9091, 2.1053, 1.3871, 1.0233, 0.814, 0.6739]
  gear_efficiencies: [0.97, 0.97, 0.97, 0.97, 0.97, 0.97]
  differential_ratio: 3.8421
  differential_efficiency: 0.98
  motor_coupling_ratio: 2.863
  motor_coupling_efficiency: 1.0
  # Annex 2 shift law: engine-speed thresholds per gear 1..6
  shift_down_speed_rpm: [750, 1500, 1500, 1500, 1500, 1500]
  shift_up_speed_rpm: [3000, 3000, 3000, 3000, 3000, 5000]

engine:
  map: engine_epa_2013_ford_1p6l_ecoboost   # shipped EPA test points (or a path to a CSV)
  torque_scale: 1.25                        # 1.6 L -> 2.0 L at equal BMEP
  fuel_scale: 1.25                          # equal BSFC
  max_torque_nm: 304.0
  max_power_kw: 150.0
  max_speed_rpm: 6300.0
  idle_speed_rpm: 750.0
  idle_fuel_speed_rpm: 1000.0               # idle fuel = map(1000 rpm, 0 N*m), thesis 1.2.2
  launch_speed_rpm: 1500.0                  # clutch-slip launch: engine speed held to pull away with more
                                            # than the idle-speed torque (a choice; SOURCES.md, docs/validation.md)

motor:
  map: motor_advisor_mc_pm49_honda_49kw     # shipped ADVISOR map (or a path to a long CSV)
  torque_scale: 0.51
  speed_scale: 1.68
  max_torque_nm: 140.0
  min_torque_nm: -140.0
  max_power_kw: 42.0

battery:
  # ADVISOR ESS_NiMH7_rc_temp.m, Panasonic prismatic 6.5 Ah 7.2 V module (NREL HPPC, 26 degC row),
  # instantaneous resistance of its RC model; see hevjax/data/SOURCES.md and docs/validation.md
  map: battery_advisor_ess_nimh7_panasonic_prismatic_6p5ah_rc
  modules_in_series: 53              # 53 x 7.2 V x 5 Ah = 1.91 kWh (the study: 1.9 kWh, 5 Ah)
  module_capacity_ah: 6.5            # capacity the module table was measured at
  capacity_ah: 5.0                   # pack capacity Q; resistance scales by module/pack capacity
  faradaic_efficiency: 0.99          # ADVISOR ESS_NIMH28_OVONIC.m: Ovonic NiMH HEV module (manufacturer data)
  soc_min: 0.30
  soc_max: 0.70
  soc_initial: 0.50
  soc_target: 0.50

simulation:
  time_step_s: 1.0

# How much unmet demand a cycle may have and still count as driven (FASTSim's SimDriveParams
# defaults: trace_miss_dist_tol, trace_miss_time_tol, trace_miss_speed_mps_tol; SOURCES.md).
# All three 0: any unmet step makes the cycle infeasible.
trace_miss:
  distance_fraction: 0.001         # missed distance / cycle distance
  time_fraction: 0.001             # delay behind the trace / cycle duration
  speed_mps: 1.0                   # largest speed shortfall, m/s
