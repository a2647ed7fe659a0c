# Calibration of the on-line strategies. Keys carry their unit; SI inside.
heuristic:                         # rule-based strategy, thesis Figure 2.3
  soc_low: 0.45                    # charge mode when SOC falls to this (until soc_high)
  soc_high: 0.55                   # electric-first mode when SOC rises to this (until soc_low)
  engine_min_power_kw: 10.0        # P_eng,min: electric-first mode keeps the engine off below it
  acceleration_max_m_s2: 2.0       # a_max: full engine power at or above this acceleration
  battery_charge_power_max_kw: 15.0
  battery_discharge_power_max_kw: 15.0
  candidates: 16                   # engine-torque candidates per step (plus the rule target and engine off)
