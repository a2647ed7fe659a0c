"""A plain NumPy, per-step loop of the heuristic strategy and the powertrain model.

An independent transcription of ``hevjax.step`` and
``hevjax.Heuristic`` (NumPy arrays over the control candidates of one step,
Python loops over cycles and steps), used as the baseline of
``experiments/bench_simulate.py`` and as a cross-check in the tests.
"""

import numpy as np


def _bracket(x, xp):
    n = xp.shape[0]
    i = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, n - 2)
    w = np.clip((x - xp[i]) / (xp[i + 1] - xp[i]), 0.0, 1.0)
    return i, w


def interp1d(x, xp, fp):
    i, w = _bracket(x, xp)
    return fp[i] * (1 - w) + fp[i + 1] * w


def interp2d(x, y, xp, yp, fp):
    i, wx = _bracket(x, xp)
    j, wy = _bracket(y, yp)
    return ((fp[i, j] * (1 - wy) + fp[i, j + 1] * wy) * (1 - wx)
            + (fp[i + 1, j] * (1 - wy) + fp[i + 1, j + 1] * wy) * wx)


class NumpyModel:
    """The vehicle as NumPy arrays (from a hevjax.VehicleParams)."""

    def __init__(self, params):
        g = lambda x: np.asarray(x, float)  # noqa: E731
        c, t, e, m, b = params.chassis, params.transmission, params.engine, params.motor, params.battery
        self.mass, self.r, self.m_eq = float(c.mass), float(c.wheel_radius), float(c.equivalent_mass)
        self.rho, self.cda, self.f1, self.f2 = float(c.air_density), float(c.drag_area), \
            float(c.rolling_coefficient), float(c.rolling_coefficient_speed)
        self.grav, self.brake_limit = float(c.gravity), float(c.brake_torque_limit)
        self.ig, self.eg = g(t.gear_ratios), g(t.gear_efficiencies)
        self.idiff, self.ediff = float(t.differential_ratio), float(t.differential_efficiency)
        self.imot, self.emot = float(t.motor_coupling_ratio), float(t.motor_coupling_efficiency)
        self.shift_down, self.shift_up = g(t.shift_down_speed), g(t.shift_up_speed)
        self.e_speed, self.e_torque, self.e_fuel = g(e.speed), g(e.torque), g(e.fuel_rate)
        self.wot_speed, self.wot_torque = g(e.full_load_speed), g(e.full_load_torque)
        self.e_tmax, self.e_pmax, self.e_wmax = float(e.max_torque), float(e.max_power), float(e.max_speed)
        self.idle, self.idle_fuel = float(e.idle_speed), float(e.idle_fuel_rate)
        self.launch = float(e.launch_speed)
        self.m_speed, self.m_torque, self.m_eff = g(m.speed), g(m.torque), g(m.efficiency)
        self.m_tmax, self.m_tmin, self.m_pmax, self.m_wmax = float(m.max_torque), float(m.min_torque), \
            float(m.max_power), float(m.max_speed)
        self.soc_grid, self.voc, self.rdis, self.rch = g(b.soc), g(b.open_circuit_voltage), \
            g(b.discharge_resistance), g(b.charge_resistance)
        self.q, self.eta_f, self.soc_lo, self.soc_hi = float(b.capacity), float(b.faradaic_efficiency), \
            float(b.soc_min), float(b.soc_max)
        self.dt = float(params.time_step)

    def engine_tmax(self, w):
        curve = interp1d(w, self.wot_speed, self.wot_torque)
        return np.clip(np.minimum(np.minimum(curve, self.e_tmax), self.e_pmax / np.maximum(w, 1e-6)), 0, None)

    def torque_limit(self, geared):
        """The most engine torque at gearbox-input speed ``geared``: at max(geared, idle), or at the
        launch speed where the clutch may slip there and that gives more."""
        low = float(self.engine_tmax(max(geared, self.idle)))
        return max(low, float(self.engine_tmax(self.launch))) if geared < self.launch else low

    def demand(self, speed):
        """Per step: v_k, a_k, wheel torque, wheel speed, gear (Annex 2)."""
        a = np.diff(speed) / self.dt
        v = speed[:-1]
        vm = v + 0.5 * a * self.dt
        roll = np.where(vm > 0, (self.f1 + self.f2 * vm) * self.mass * self.grav, 0.0)
        force = self.m_eq * a + 0.5 * self.rho * self.cda * vm**2 + roll
        torque = np.where(vm > 0, force * self.r, 0.0)
        gears = np.zeros(v.size, int)
        gears[0] = 1 if (torque[0] > 0 and v[0] == 0) else 0  # a launch at step 0
        for k in range(1, v.size):
            gp = gears[k - 1]
            gi = max(gp, 1) - 1
            w = v[k - 1] / self.r * self.ig[gi] * self.idiff if gp != 0 else 0.0
            if torque[k] > 0 and (gp == 0 or v[k] == 0):  # Annex 2, and a launch from standstill
                gears[k] = 1
            elif w > self.shift_up[gi] and gp < self.ig.size:
                gears[k] = gp + 1
            elif w < self.shift_down[gi] and gp > 1:
                gears[k] = gp - 1
            elif v[k] == 0:
                gears[k] = 0
            else:
                gears[k] = gp
        return v, a, torque, vm / self.r, gears

    def step(self, soc, on, t_req, wheel_torque, wheel_speed, gear):
        """Candidates ``on``/``t_req`` (arrays) at one state; returns fuel, motor power, soc, feasible."""
        gi = min(max(gear, 1), self.ig.size) - 1
        ratio, eff = self.ig[gi] * self.idiff, self.eg[gi] * self.ediff
        engaged = gear > 0 and wheel_speed > 0
        running = on & engaged
        idle = on & (not engaged)
        geared = wheel_speed * ratio
        low = max(geared, self.idle)
        t_low, t_launch = float(self.engine_tmax(low)), float(self.engine_tmax(self.launch))
        # the clutch slips at the launch speed for a torque beyond the engine at max(geared, idle)
        launching = (geared < self.launch) & (t_launch > t_low) & (np.asarray(t_req) > t_low)
        w_run = np.where(launching, self.launch, low)
        w_eng = np.where(running, w_run, np.where(idle, self.idle, 0.0))
        tmax = np.where(launching, t_launch, t_low)
        t_eng = np.where(running, np.clip(t_req, 0, tmax), 0.0)
        cutoff = (t_eng <= 0) & (wheel_torque <= 0)
        fuel = np.where(idle, self.idle_fuel, np.where(running & ~cutoff,
                        interp2d(np.broadcast_to(w_eng, np.shape(t_eng)), t_eng, self.e_speed, self.e_torque, self.e_fuel), 0.0)) * self.dt
        mratio, meff = self.imot * self.idiff, self.emot * self.ediff
        w_mot = wheel_speed * mratio
        rest = wheel_torque - t_eng * ratio * eff
        needed = np.where(rest >= 0, rest / (mratio * meff), rest * meff / mratio)
        cap = self.m_pmax / w_mot if w_mot > 0 else np.inf
        lo, hi = max(self.m_tmin, -cap), min(self.m_tmax, cap)
        t_mot = np.clip(needed, lo, hi)
        at_wheel = np.where(t_mot >= 0, t_mot * mratio * meff, t_mot * mratio / meff)
        short = rest - at_wheel
        unmet = short > 1e-6 * max(1.0, abs(wheel_torque))
        brake = np.minimum(short, 0.0)
        eta = interp2d(np.full_like(t_mot, w_mot), t_mot, self.m_speed, self.m_torque, self.m_eff)
        mech = t_mot * w_mot
        p = np.where(t_mot > 0, mech / eta, np.where(t_mot < 0, mech * eta, 0.0))
        voc = interp1d(soc, self.soc_grid, self.voc)
        r = np.where(p > 0, interp1d(soc, self.soc_grid, self.rdis), interp1d(soc, self.soc_grid, self.rch))
        disc = voc**2 - 4 * p * r
        ok = disc >= 0
        current = 2 * p / (voc + np.sqrt(np.where(ok, disc, 0.0)))
        soc_next = soc - np.where(current < 0, current * self.eta_f, current) * self.dt / self.q
        curtail = (wheel_torque < 0) & (t_mot < 0) & (~ok | (soc_next > self.soc_hi))
        p = np.where(curtail, 0.0, p)
        soc_next = np.where(curtail, soc, soc_next)
        ok = ok | curtail
        brake = np.where(curtail, rest, brake)
        feasible = (~unmet & (brake >= self.brake_limit) & ok & (soc_next >= self.soc_lo) & (soc_next <= self.soc_hi)
                    & ~(running & (geared > self.e_wmax)) & (w_mot <= self.m_wmax) & ~(idle & (t_req > 0)))
        return fuel, p, soc_next, feasible, on


def optimal_line(model, n=256):
    out = []
    for w in model.e_speed:
        levels = np.linspace(1.0 / n, 1.0, n) * model.engine_tmax(w)
        bsfc = interp2d(np.full(n, w), levels, model.e_speed, model.e_torque, model.e_fuel) / (levels * max(w, 1e-6))
        out.append(levels[np.argmin(bsfc)])
    return np.asarray(out)


def heuristic_cycle(model, h, speed, soc0=0.5, line=None):
    """Run the heuristic (a hevjax.Heuristic's thresholds) on one cycle; returns (fuel kg, final SOC)."""
    line = optimal_line(model) if line is None else line
    soc_low, soc_high, soc_assist, p_assist = float(h.soc_low), float(h.soc_high), float(h.soc_assist), \
        float(h.assist_power)
    p_min, a_max = float(h.engine_min_power), float(h.acceleration_max)
    p_ch, p_dis, n = float(h.charge_power_max), float(h.discharge_power_max), h.candidates
    v, a, torque, wheel_speed, gears = model.demand(speed)
    soc, charging, assisting, fuel = soc0, False, False, 0.0
    for k in range(v.size):
        g = gears[k]
        gi = min(max(g, 1), model.ig.size) - 1
        ratio, eff = model.ig[gi] * model.idiff, model.eg[gi] * model.ediff
        w = max(wheel_speed[k] * ratio, model.idle)
        tmax = model.torque_limit(wheel_speed[k] * ratio)
        power = torque[k] * wheel_speed[k]
        engaged = g > 0 and wheel_speed[k] > 0
        t_opt = min(float(interp1d(w, model.e_speed, line)), tmax)
        t_dem = torque[k] / (ratio * eff) if (g > 0 and torque[k] > 0) else 0.0
        charging = True if soc <= soc_low else (False if soc >= soc_high else charging)
        assisting = False if soc <= soc_low else (True if soc >= soc_assist else (assisting and soc > soc_high))
        if charging:
            on, tq = True, max(t_opt, t_dem)
        elif assisting:  # the motor takes p_assist of the demand
            on, tq = power - p_assist > p_min, min(t_dem * min(max(1 - p_assist / power, 0), 1) if power > 0 else
                                                   t_dem, tmax)
        else:
            on, tq = power > p_min, min(t_dem, tmax)
        full = a[k] >= a_max
        on = (on or full) and engaged and power >= 0
        tq = tmax if full else tq
        tq = min(tq, tmax) if on else 0.0
        cand_on = np.concatenate([[on, False], np.ones(n + 1, bool)])  # + the exact-demand candidate
        cand_t = np.concatenate([[tq, 0.0], np.linspace(0.0, 1.0, n) * tmax, [min(t_dem, tmax)]])
        f, p, s, feas, _ = model.step(soc, cand_on, cand_t, torque[k], wheel_speed[k], g)
        admissible = feas & (p <= p_dis) & (p >= -p_ch)
        dist = np.abs(cand_t - tq) + 1e4 * (cand_on != on)
        if admissible.any():
            i = np.argmin(np.where(admissible, dist, np.inf))
        elif feas.any():
            i = np.argmin(np.where(feas, dist, np.inf))
        else:
            i = 0
        fuel += f[i]
        soc = float(s[i])
    return fuel, soc


def thermal_cycle(model, speed):
    """Pure thermal on one cycle (engine alone, no motor); returns fuel kg."""
    saved = model.m_tmax, model.m_tmin, model.m_pmax
    model.m_tmax = model.m_tmin = model.m_pmax = 0.0
    try:
        v, a, torque, wheel_speed, gears = model.demand(speed)
        fuel = 0.0
        for k in range(v.size):
            g = gears[k]
            gi = min(max(g, 1), model.ig.size) - 1
            t_dem = torque[k] / (model.ig[gi] * model.idiff * model.eg[gi] * model.ediff) \
                if (g > 0 and torque[k] > 0) else 0.0
            f, _, _, _, _ = model.step(0.5, np.ones(1, bool), np.array([t_dem]), torque[k], wheel_speed[k], g)
            fuel += f[0]
        return fuel
    finally:
        model.m_tmax, model.m_tmin, model.m_pmax = saved


def dp_cycle(model, speed, n_soc=401, n_torques=41, tol=0.005, soc_target=0.5):
    """Plain NumPy DP (backward recursion over a SOC grid, same controls and boundary rule as hevjax)."""
    v, a, torque, wheel_speed, gears = model.demand(speed)
    grid = np.linspace(model.soc_lo, model.soc_hi, n_soc)
    eps = 1e-9
    j = np.where((grid >= soc_target - tol - eps) & (grid <= soc_target + tol + eps), 0.0, np.inf)
    for k in range(v.size - 1, -1, -1):
        g = gears[k]
        gi = min(max(g, 1), model.ig.size) - 1
        tmax = model.torque_limit(wheel_speed[k] * model.ig[gi] * model.idiff)
        t_dem = torque[k] / (model.ig[gi] * model.idiff * model.eg[gi] * model.ediff) \
            if (g > 0 and torque[k] > 0) else 0.0
        on = np.concatenate([[False], np.ones(n_torques + 1, bool)])  # + the exact-demand candidate
        t = np.concatenate([[0.0], np.linspace(0.0, 1.0, n_torques) * tmax, [min(t_dem, tmax)]])
        fuel, _, soc_next, feasible, _ = model.step(grid[:, None], on[None, :], t[None, :], torque[k],
                                                    wheel_speed[k], g)
        fuel = np.broadcast_to(fuel, soc_next.shape)
        i = np.clip(np.searchsorted(grid, soc_next, side="right") - 1, 0, n_soc - 2)
        wgt = np.clip((soc_next - grid[i]) / (grid[i + 1] - grid[i]), 0, 1)
        j0, j1 = j[i], j[i + 1]
        bad = ((~np.isfinite(j0)) & (wgt < 1)) | ((~np.isfinite(j1)) & (wgt > 0)) | (soc_next < grid[0]) | \
            (soc_next > grid[-1])
        future = np.where(bad, np.inf, np.where(np.isfinite(j0), j0, 0) * (1 - wgt) + np.where(np.isfinite(j1), j1, 0) * wgt)
        q = np.where(feasible, fuel + future, np.inf)
        j = q.min(axis=1)
    return float(np.interp(0.5, grid, j))
