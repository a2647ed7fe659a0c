# Calibration of the on-line strategies. Keys carry their unit; SI inside.
heuristic:                         # rule-based strategy, thesis Figure 2.3
  soc_low: 0.45                    # charge mode when SOC falls to this (until soc_high)
  soc_high: 0.55                   # electric-first mode when SOC rises to this (until soc_low)
  engine_min_power_kw: 10.0        # P_eng,min: electric-first mode keeps the engine off below it
  acceleration_max_m_s2: 2.0       # a_max: full engine power at or above this acceleration
  battery_charge_power_max_kw: 15.0
  battery_discharge_power_max_kw: 15.0
  soc_assist: 0.60                 # assist mode when SOC rises to this (until soc_high); 1.0: none (Fig. 2.3 as printed)
  assist_power_kw: 10.0            # the motor's share of the demand in assist mode (hevjax's choice, docs/heuristic.md)
  candidates: 16                   # engine-torque candidates per step (plus the rule target and engine off)

ecms:                              # adaptive ECMS, thesis 2.34-2.38: s_k = s0 - kp (x_k - 0.50)
  equivalence_factor: auto         # s0; auto: mean PMP-equivalent factor over the shipped reference cycles
  kp: 3.0                          # per unit SOC (SOC as a fraction)
  psi_kg_per_event: 0.0            # engine-event cost; 0 = unconstrained ECMS
  torques: 41                      # engine-torque candidates per step (plus engine off)

ecms_predictive:                   # ECMS deciding the engine state by a look-ahead over the dwell window
  equivalence_factor: auto         # s0, as ecms (docs/driveability.md: "ECMS that looks ahead")
  kp: 8.0                          # per unit SOC: ECMS's k_p under the 20 s dwell (Table 4.3)
  psi_kg_per_event: 0.0001         # engine-event cost
  lookahead_weight: 0.125          # weight of the expected cost over the window; 0 = ECMS (calibrated: docs/results.md)
  horizon_s: 20.0                  # the look-ahead window: the minimum dwell time
  torques: 41                      # engine-torque candidates per step (plus engine off)

sdp:                               # stochastic dynamic programming, thesis 2.39-2.41 (hevjax sdp solve)
  alpha_kg: 10.0                   # terminal cost alpha (x - 0.50)^2 at key-off, kg per unit SOC^2
  beta_kg_per_event: 0.0005        # engine-event cost in the stage cost
  soc_points: 41                   # SOC grid over the window [0.30, 0.70]
  speed_step_m_s: 1.0              # speed grid 0 .. top speed of the reference cycles
  acceleration_step_m_s2: 0.25
  acceleration_limit_m_s2: 4.0     # acceleration grid -4 .. 4 m/s^2
  torques: 21                      # engine-torque candidates (plus engine off)

driveability:                      # rules on top of any on-line strategy (thesis chapter 4); each on its own switch
  minimum_dwell: false             # no engine state change before minimum_dwell_s in the present state
  minimum_dwell_s: 20.0
  soc_margin: 0.02                 # SOC within this of 0.30 or 0.70: the rules give way
  steep_deceleration_m_s2: 1.5     # decelerating at least this forces the engine off (not given by the thesis)
  noise: false                     # engine off below 20 km/h; torque capped between 20 and 50 km/h
  noise_engine_off_below_kmh: 20.0
  noise_torque_cap_until_kmh: 50.0
  noise_reference_acceleration_m_s2: 1.0   # the cap joins the engine torques needed at 20 and 50 km/h with it
  high_speed: false                # engine on above 100 km/h, released below 80 km/h
  high_speed_on_above_kmh: 100.0
  high_speed_release_below_kmh: 80.0
  deceleration: false              # engine off after 3 s of negative wheel torque
  deceleration_after_s: 3.0
