"""Two uses of the generic DP solver ``hevjax.dp`` without hevjax's vehicle.

1. ``reservoir``: a water reservoir (state: level, control: release, exogenous:
   inflow and demand), cost = squared shortfall, final level in a target band.
2. ``simple_hev``: a user's own parallel hybrid in ten lines: Willans-line
   engine, constant-efficiency motor, ideal battery; state SOC, control battery
   power, exogenous wheel power; final SOC back to its start.

Run: ``python experiments/dp_examples.py``.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hevjax import dp  # noqa: E402


def reservoir(n_steps=48, seed=0):
    rng = np.random.default_rng(seed)
    inflow = jnp.asarray(rng.uniform(0.0, 2.0, n_steps))
    demand = jnp.asarray(1.0 + 0.5 * np.sin(np.arange(n_steps) / 4.0))

    def model(x, u, exo):
        q_in, d = exo
        nxt = x + q_in - u
        return nxt, (u[0] - d) ** 2, (nxt[0] >= 0.0) & (nxt[0] <= 10.0)

    levels = jnp.linspace(0.0, 10.0, 101)
    releases = jnp.linspace(0.0, 3.0, 31)[:, None]
    return dp.dp_solve(model, (levels,), releases, (inflow, demand), (jnp.array([5.0]), jnp.array([10.0])),
                       jnp.array([5.0]))


def simple_hev(n_steps=600, seed=0):
    """Wheel power from a random speed trace; returns (DP solution, engine-only fuel in kg)."""
    rng = np.random.default_rng(seed)
    power = jnp.asarray(np.clip(np.convolve(rng.normal(5e3, 12e3, n_steps), np.ones(8) / 8, "same"), -20e3, 60e3))
    lhv, e_batt, eta_motor = 42.5e6, 1.5e3 * 3600, 0.9

    def fuel_rate(p_engine):  # Willans line: kg/s, zero when the engine is off (p <= 0)
        return jnp.where(p_engine > 0, (p_engine / 0.38 + 2.5e3) / lhv, 0.0)

    def model(x, u, p_wheel):
        p_batt = u[0]  # W, > 0 discharging
        p_motor = jnp.where(p_batt > 0, p_batt * eta_motor, p_batt / eta_motor)
        p_engine = p_wheel - p_motor
        ok = (p_engine >= 0) | (p_wheel < 0)  # braking: the excess goes to the brakes
        nxt = x - p_batt / e_batt
        return nxt, fuel_rate(jnp.maximum(p_engine, 0.0)), ok & (nxt[0] >= 0.3) & (nxt[0] <= 0.7)

    soc = jnp.linspace(0.3, 0.7, 201)
    controls = jnp.linspace(-20e3, 20e3, 41)[:, None]
    sol = dp.dp_solve(model, (soc,), controls, power, (jnp.array([0.49]), jnp.array([0.51])), jnp.array([0.5]))
    engine_only = float(jnp.sum(fuel_rate(jnp.maximum(power, 0.0))))
    return sol, engine_only


if __name__ == "__main__":
    r = reservoir()
    print(f"reservoir: feasible {bool(r.feasible)}, cost {float(r.total_cost):.3f}, "
          f"final level {float(r.states[-1, 0]):.2f}")
    hev, engine_only = simple_hev()
    print(f"simple HEV: feasible {bool(hev.feasible)}, fuel {float(hev.total_cost):.4f} kg "
          f"(engine only {engine_only:.4f} kg), final SOC {float(hev.states[-1, 0]):.4f}")
