"""Independent NumPy reference code for the tests (literal transcriptions of the thesis)."""

import numpy as np


def annex2_gears(speed, torque_wheels, wheel_radius, gear_ratios, differential_ratio, n_min_rpm, n_max_rpm,
                 launch=False):
    """Line-by-line transcription of the thesis Annex 2 MATLAB code (1-based -> 0-based).

    ``speed``: Vehicle_Speed samples (m/s), length Cycle_Length; ``torque_wheels``:
    Torque_Wheels per sample (index ii); returns Gear_Number (length Cycle_Length).
    ``launch``: hevjax's launch rule on top (first gear for a positive demand at zero speed,
    whatever the previous gear, and at the first sample).
    """
    cycle_length = len(speed)
    ratio_primary_to_wheel = [g * differential_ratio for g in gear_ratios]
    gear_number = [1 if launch and torque_wheels[0] > 0 and speed[0] == 0 else 0]
    engine_speed = [0.0]
    for ii in range(2, cycle_length):  # MATLAB: for ii = 2:Cycle_Length-1
        i = ii - 1  # 0-based index of MATLAB's ii
        engine_speed.append((gear_number[i - 1] != 0)
                            * speed[i - 1] / wheel_radius * ratio_primary_to_wheel[max(gear_number[i - 1], 1) - 1]
                            * 30 / np.pi)
        if torque_wheels[i] > 0 and (gear_number[i - 1] == 0 or (launch and speed[i] == 0)):
            gear_number.append(1)
        elif engine_speed[i] > n_max_rpm[max(gear_number[i - 1], 1) - 1] and gear_number[i - 1] < 6:
            gear_number.append(gear_number[i - 1] + 1)
        elif engine_speed[i] < n_min_rpm[max(gear_number[i - 1], 1) - 1] and gear_number[i - 1] > 1:
            gear_number.append(gear_number[i - 1] - 1)
        elif speed[i] == 0:
            gear_number.append(0)
        else:
            gear_number.append(gear_number[i - 1])
    gear_number.append(0)  # Gear_Number(end+1) = 0
    engine_speed.append(0.0)
    return np.array(gear_number)


def road_load_energies(speed, slope, dt, m, m_eq, rho, cda, fr1, fr2, g):
    """Kinetic-energy change, resistive energy and m g dh of a sampled cycle, NumPy float64."""
    v0, v1 = speed[:-1], speed[1:]
    vm = 0.5 * (v0 + v1)
    kinetic = 0.5 * m_eq * (speed[-1] ** 2 - speed[0] ** 2)
    aero = 0.5 * rho * cda * vm**2
    rolling = np.where(vm > 0, (fr1 + fr2 * vm) * m * g * np.cos(slope[:-1]), 0.0)
    resistive = np.sum((aero + rolling) * vm * dt)
    dh = np.sum(np.sin(slope[:-1]) * vm * dt)
    return kinetic, resistive, m * g * dh
