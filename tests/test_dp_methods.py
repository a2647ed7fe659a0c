"""The generic DP's boundary methods, n-D states, chunking and policy-only storage.

References: brute-force enumeration of control sequences (tiny grid-aligned problems and an
exact sub-cell lattice), and a plain NumPy transcription of DynaProg's penalty rule.
"""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hevjax import dp

METHODS = ["strict", "level_set", "penalty"]


def _enumerate(step, x0, n_controls, n, in_target):
    """Cheapest feasible control sequence by enumeration (inf if none)."""
    best = np.inf
    for seq in itertools.product(range(n_controls), repeat=n):
        x, total, ok = x0, 0.0, True
        for k, j in enumerate(seq):
            x, c, feas = step(x, j, k)
            if not feas:
                ok = False
                break
            total += c
        if ok and in_target(x):
            best = min(best, total)
    return best


def _assert_equals_enumeration(sol, expected):
    """The DP's path is infeasible exactly where enumeration finds none, else it costs the same."""
    if np.isinf(expected):
        assert not bool(sol.feasible) and np.isinf(float(sol.total_cost))
    else:
        assert bool(sol.feasible)
        assert float(sol.total_cost) == pytest.approx(expected, abs=1e-9)


# --- tiny grid-aligned problems: every method equals brute force, with either store ------------

MOVES_3D = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=3)))[::2]  # 14 controls


def _model_3d(x, u, w):
    cost = (u[0] - w[0]) ** 2 + 0.5 * (u[1] + w[1]) ** 2 + 0.3 * (u[2] - w[2]) ** 2 + 0.1 * x[0] * x[2]
    nxt = x + u
    return nxt, cost, ~((nxt[0] == 1.0) & (nxt[1] == 1.0) & (nxt[2] == 0.0))  # one forbidden node


@pytest.mark.parametrize("store", ["cost_to_go", "policy"])
@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=8, deadline=None)
@given(n=st.integers(1, 3), weights=st.lists(st.floats(-1.5, 1.5), min_size=9, max_size=9),
       x0=st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(0, 2)))
def test_3d_equals_brute_force(method, store, n, weights, x0):
    # the horizon padded to 3 steps, the steps past n masked: one program for every n (tests/test_dp.py:
    # a masked step is the identity)
    w = jnp.asarray(np.reshape(weights, (3, 3)))
    sol = _solve_3d(w, jnp.arange(3) < n, jnp.asarray(x0, float), method, store)
    wn = np.reshape(weights, (3, 3))

    def step(x, j, k):
        u = MOVES_3D[j]
        nxt = x + u
        c = (u[0] - wn[k, 0]) ** 2 + 0.5 * (u[1] + wn[k, 1]) ** 2 + 0.3 * (u[2] - wn[k, 2]) ** 2 + 0.1 * x[0] * x[2]
        ok = bool(np.all((nxt >= 0) & (nxt <= 2))) and not (nxt[0] == 1 and nxt[1] == 1 and nxt[2] == 0)
        return nxt, c, ok

    expected = _enumerate(step, np.asarray(x0, float), len(MOVES_3D), n,
                          lambda x: bool(np.all((x >= [1, 0, 0]) & (x <= [2, 1, 2]))))
    _assert_equals_enumeration(sol, expected)


@functools.partial(jax.jit, static_argnames=("method", "store"))
def _solve_3d(w, mask, x0, method, store):
    grids = (jnp.arange(3.0), jnp.arange(3.0), jnp.arange(3.0))
    target = (jnp.array([1.0, 0.0, 0.0]), jnp.array([2.0, 1.0, 2.0]))
    return dp.dp_solve(_model_3d, grids, jnp.asarray(MOVES_3D), w, target, x0, mask=mask, boundary=method,
                       store=store)


def _model_1d(x, u, exo):
    w, bad_row = exo
    cost = (u[0] - 0.3 * w) ** 2 + 0.1 * w * x[0]
    ok = ~bad_row[jnp.clip(x[0].astype(int), 0, 4)]
    return x + u, cost, ok


@pytest.mark.parametrize("store", ["cost_to_go", "policy"])
@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 5), weights=st.lists(st.floats(-3, 3), min_size=5, max_size=5), x0=st.integers(0, 4),
       goal=st.integers(0, 4), forbidden=st.sets(st.tuples(st.integers(0, 4), st.integers(0, 4)), max_size=4))
def test_1d_equals_brute_force_every_method(method, store, n, weights, x0, goal, forbidden):
    controls = np.array([[-1.0], [0.0], [1.0]])
    bad = np.zeros((5, 5), bool)
    for k, x in forbidden:
        bad[k, x] = True

    def step(x, j, k):
        u = controls[j, 0]
        cost = (u - 0.3 * weights[k]) ** 2 + 0.1 * weights[k] * x
        return x + u, cost, (not bad[k, int(x)]) and 0 <= x + u <= 4

    sol = _solve_1d(jnp.asarray(weights), jnp.asarray(bad), jnp.arange(5) < n, jnp.asarray([float(x0)]),
                    jnp.asarray(float(goal)), method, store)  # 5 steps, those past n masked: one program
    expected = _enumerate(step, float(x0), 3, n, lambda x: x == goal)
    _assert_equals_enumeration(sol, expected)


@functools.partial(jax.jit, static_argnames=("method", "store"))
def _solve_1d(w, bad, mask, x0, goal, method, store):
    return dp.dp_solve(_model_1d, (jnp.arange(5.0),), jnp.array([[-1.0], [0.0], [1.0]]), (w, bad),
                       (goal[None], goal[None]), x0, mask=mask, boundary=method, store=store)


# --- a rule that gives way (dp.Prefer): brute force applies the rule per state -------------------


def _model_give_way(x, u, exo):
    w, rule = exo  # rule[k, x]: 0 free, 1 hold the state (u = 0), 2 move up (u = +1)
    cost = (u[0] - 0.3 * w) ** 2 + 0.1 * w * x[0]
    nxt = x + u
    feasible = (nxt[0] >= 0) & (nxt[0] <= 4) & ~((nxt[0] == 2) & (w > 2))
    r = rule[jnp.clip(x[0].astype(int), 0, 4)]
    preferred = feasible & ((r == 0) | ((r == 1) & (u[0] == 0)) | ((r == 2) & (u[0] == 1)))
    return nxt, cost, dp.Prefer(preferred=preferred, feasible=feasible)


@functools.partial(jax.jit, static_argnames=("method", "store", "memory_mb"))
def _solve_give_way(w, rule, mask, x0, goal, method, store, memory_mb=16.0):
    return dp.dp_solve(_model_give_way, (jnp.arange(5.0),), jnp.array([[-1.0], [0.0], [1.0]]), (w, rule),
                       (goal[None], goal[None]), x0, mask=mask, boundary=method, store=store, memory_mb=memory_mb)


@pytest.mark.parametrize("store", ["cost_to_go", "policy"])
@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 5), weights=st.lists(st.floats(-3, 3), min_size=5, max_size=5), x0=st.integers(0, 4),
       goal=st.integers(0, 4), rules=st.lists(st.lists(st.integers(0, 2), min_size=5, max_size=5), min_size=5,
                                              max_size=5))
def test_prefer_gives_way_as_brute_force_does(method, store, n, weights, x0, goal, rules):
    """At each state the controls the rule prefers, if any is feasible, else every feasible one."""
    controls = np.array([-1.0, 0.0, 1.0])
    rule = np.asarray(rules)

    def feasible(x, u, k):
        return 0 <= x + u <= 4 and not (x + u == 2 and weights[k] > 2)

    def preferred(x, u, k):
        r = rule[k, int(x)]
        return feasible(x, u, k) and (r == 0 or (r == 1 and u == 0) or (r == 2 and u == 1))

    def step(x, j, k):
        u = controls[j]
        cost = (u - 0.3 * weights[k]) ** 2 + 0.1 * weights[k] * x
        gives_way = not any(preferred(x, v, k) for v in controls)
        return x + u, cost, feasible(x, u, k) if gives_way else preferred(x, u, k)

    steps = jnp.arange(5) < n  # 5 steps, those past n masked: one program for every n
    sol = _solve_give_way(jnp.asarray(weights), jnp.asarray(rule), steps, jnp.asarray([float(x0)]),
                          jnp.asarray(float(goal)), method, store)
    expected = _enumerate(step, float(x0), 3, n, lambda x: x == goal)
    _assert_equals_enumeration(sol, expected)
    # controls in chunks of one: the rule's "any preferred" still sees every control
    chunked = _solve_give_way(jnp.asarray(weights), jnp.asarray(rule), steps, jnp.asarray([float(x0)]),
                              jnp.asarray(float(goal)), method, store, memory_mb=1e-6)
    np.testing.assert_array_equal(np.asarray(chunked.controls), np.asarray(sol.controls))
    assert float(chunked.total_cost) == float(sol.total_cost) or np.isinf(expected)


# --- the level set on sub-cell moves and tight windows ---------------------------------------

FINE = 10  # the exact problem lives on a lattice 10x finer than the DP's grid
CELLS = 10
MOVES = np.arange(-20, 21, 2)  # fine units per step (up to 2 cells), before the drift


@jax.jit
def _level_set_solve(drift, weight, x0, low, high):
    def model(x, u, exo):
        d, a = exo
        nxt = x + (u[0] + d) / FINE
        return nxt, 1.0 + a * (u[0] / 20.0) ** 2 + 0.02 * x[0], (nxt[0] >= 0) & (nxt[0] <= CELLS)

    grid = dp.UniformGrid(0.0, float(CELLS), CELLS + 1)
    return dp.dp_solve(model, (grid,), jnp.asarray(MOVES, float)[:, None], (drift, weight), (low[None], high[None]),
                       x0[None], boundary="level_set")


def _exact_lattice_optimum(drift, weight, x0, low, high):
    """Every reachable state is a lattice point: exhaustive DP over the lattice, no interpolation."""
    top = CELLS * FINE
    xs = np.arange(top + 1)
    j = np.where((xs >= low * FINE) & (xs <= high * FINE), 0.0, np.inf)
    for k in range(len(drift) - 1, -1, -1):
        nxt = xs[:, None] + MOVES[None, :] + drift[k]
        ok = (nxt >= 0) & (nxt <= top)
        cost = 1.0 + weight[k] * (MOVES[None, :] / 20.0) ** 2 + 0.02 * xs[:, None] / FINE
        j = np.where(ok, cost + j[np.clip(nxt, 0, top)], np.inf).min(axis=1)
    return j[x0]


@settings(max_examples=60, deadline=None)
@given(n=st.sampled_from([8, 30]), seed=st.integers(0, 2**31 - 1), x0=st.integers(0, CELLS * FINE),
       low=st.integers(0, CELLS - 1), width=st.integers(1, 3))
def test_level_set_finds_what_exact_enumeration_finds(n, seed, x0, low, width):
    """On about half the steps ('standstill') the state drifts by 0-3 tenths of a cell whatever
    the control; the target window is 1-3 cells (2-4 nodes). Whenever the exact problem on the
    10x finer lattice is feasible, the level-set DP's path is feasible and within 1 % of its
    optimum (a path of the exact problem, so never below it)."""
    rng = np.random.default_rng(seed)
    drift = np.where(rng.uniform(size=n) < 0.5, rng.integers(-3, 1, n), 0)
    weight = rng.uniform(0.1, 2.0, n)
    high = min(low + width, CELLS)
    expected = _exact_lattice_optimum(drift, weight, x0, low, high)
    sol = _level_set_solve(jnp.asarray(drift, float), jnp.asarray(weight), jnp.asarray(x0 / FINE),
                           jnp.asarray(float(low)), jnp.asarray(float(high)))
    if np.isfinite(expected):
        assert bool(sol.feasible), (expected, sol.result, np.asarray(sol.states[:, 0]))
        assert expected - 1e-9 <= float(sol.total_cost) <= 1.01 * expected
    else:
        assert not bool(sol.feasible)


def test_strict_loses_a_cell_per_subcell_step_where_level_set_does_not():
    # 24 driving steps, then 8 standstill steps that drift 1/8 cell whatever the control (an auxiliary
    # load at a stop); a one-cell target: strict loses a cell per standstill step and finds nothing,
    # the level set finds the optimum
    def model(x, u, k):
        return x + jnp.where(k < 24, u, 0.0) - 0.125, 1.0 + u[0] ** 2 * (k < 24), jnp.bool_(True)

    grid = jnp.linspace(0.0, 10.0, 11)
    controls = jnp.array([[0.0], [1.0]])
    target = (jnp.array([5.0]), jnp.array([6.0]))
    strict = dp.dp_solve(model, (grid,), controls, jnp.arange(32), target, jnp.array([5.5]), boundary="strict")
    level = dp.dp_solve(model, (grid,), controls, jnp.arange(32), target, jnp.array([5.5]))
    assert not bool(strict.feasible) and strict.result == dp.DPResult.missed_target
    assert np.isinf(float(strict.total_cost))
    assert not np.isfinite(np.asarray(strict.cost_to_go[0])).any()
    assert bool(level.feasible) and 5.0 <= float(level.states[-1, 0]) <= 6.0
    assert float(level.total_cost) == pytest.approx(32 + 4, abs=1e-9)  # four moves up: the optimum


# --- penalty: DynaProg's documented rule, transcribed in NumPy -------------------------------


def _interp_linear(values, grids, x):
    """Multilinear interpolation with linear extrapolation (MATLAB griddedInterpolant 'linear')."""
    idx, wts = [], []
    for k, g in enumerate(grids):
        i = int(np.clip(np.searchsorted(g, x[k], side="right") - 1, 0, len(g) - 2))
        idx.append(i)
        wts.append((x[k] - g[i]) / (g[i + 1] - g[i]))
    total = 0.0
    for corner in itertools.product([0, 1], repeat=len(grids)):
        weight = 1.0
        for k, up in enumerate(corner):
            weight *= wts[k] if up else 1.0 - wts[k]
        total += weight * values[tuple(i + up for i, up in zip(idx, corner))]
    return total


def _dynaprog_penalty(step, grids, controls, n, low, high, x0, my_inf, shape, factors, enforce, terminal):
    mesh = np.meshgrid(*grids, indexing="ij")
    nodes = np.stack([m.ravel() for m in mesh], -1)
    g_shape = tuple(len(g) for g in grids)
    vf = terminal(nodes).astype(float)
    if shape == "rift":
        vf = np.where(np.all((nodes >= low) & (nodes <= high), -1), vf, my_inf)
    else:
        vf = vf + np.sum(factors * (np.maximum(low - nodes, 0) + np.maximum(nodes - high, 0)), -1)
    vfs = [vf.reshape(g_shape)]

    def q(x, k, vf_next):
        out = np.empty(len(controls))
        for j, u in enumerate(controls):
            nxt, c, ok = step(x, u, k)
            off = any(nxt[i] < grids[i][0] or nxt[i] > grids[i][-1] for i in range(len(grids)))
            out[j] = my_inf if (not ok or (enforce and off)) else c + _interp_linear(vf_next, grids, nxt)
        return out

    for k in range(n - 1, -1, -1):
        vf = np.array([q(x, k, vfs[0]).min() for x in nodes]).reshape(g_shape)
        vfs.insert(0, vf)
    x, path = np.asarray(x0, float), []
    for k in range(n):
        j = int(np.argmin(q(x, k, vfs[k + 1])))
        x, c, _ = step(x, controls[j], k)
        path.append(j)
    return np.stack(vfs), path, x


@pytest.mark.parametrize("shape,enforce", [("rift", True), ("linear", True), ("linear", False)])
def test_penalty_equals_numpy_transcription_of_dynaprog(shape, enforce):
    rng = np.random.default_rng(7)
    n = 5
    grids = [np.linspace(0.0, 1.0, 6), np.array([0.0, 0.3, 0.7, 1.0])]
    controls = np.array(list(itertools.product([-0.25, 0.0, 0.2], [-0.3, 0.0, 0.35])))
    a = rng.uniform(0.5, 2.0, (n, 2))
    drift = rng.uniform(-0.08, 0.08, (n, 2))
    low, high = np.array([0.4, 0.2]), np.array([0.6, 0.8])

    def step_np(x, u, k):
        nxt = x + u * a[k] * 0.5 + drift[k]
        cost = 1.0 + np.sum(a[k] * u ** 2) + 0.2 * x[0] * x[1]
        return nxt, cost, bool(abs(u[0] - u[1]) < 0.6 or x[0] > 0.3)

    def model(x, u, exo):
        ak, dk = exo
        nxt = x + u * ak * 0.5 + dk
        cost = 1.0 + jnp.sum(ak * u ** 2) + 0.2 * x[0] * x[1]
        return nxt, cost, (jnp.abs(u[0] - u[1]) < 0.6) | (x[0] > 0.3)

    factors = np.array([3.0, 5.0])
    terminal = lambda s: 0.5 * s[..., 0]  # noqa: E731
    ref_vf, ref_path, ref_x = _dynaprog_penalty(step_np, grids, controls, n, low, high, np.array([0.5, 0.5]), 1e6,
                                                shape, factors, enforce, terminal)
    boundary = dp.Penalty(value=1e6, shape=shape, factors=jnp.asarray(factors), enforce_state_grid=enforce)
    sol = dp.dp_solve(model, tuple(jnp.asarray(g) for g in grids), jnp.asarray(controls),
                      (jnp.asarray(a), jnp.asarray(drift)), (jnp.asarray(low), jnp.asarray(high)),
                      jnp.array([0.5, 0.5]), terminal_cost=lambda s: 0.5 * s[0], boundary=boundary)
    np.testing.assert_allclose(np.asarray(sol.cost_to_go), ref_vf, rtol=1e-9, atol=1e-9)
    assert list(np.asarray(sol.controls)) == ref_path
    np.testing.assert_allclose(np.asarray(sol.states[-1]), ref_x, rtol=1e-12, atol=1e-12)


def test_penalty_reports_infeasibility_honestly():
    # a target out of reach: the penalty keeps the cost-to-go finite, the solution says infeasible
    def model(x, u, k):
        return x + u, jnp.asarray(1.0), jnp.bool_(True)

    sol = dp.dp_solve(model, (jnp.linspace(0.0, 10.0, 11),), jnp.array([[0.0], [1.0]]), jnp.arange(3),
                      (jnp.array([9.0]), jnp.array([10.0])), jnp.array([0.0]), boundary="penalty")
    assert np.all(np.isfinite(np.asarray(sol.cost_to_go)))
    assert not bool(sol.feasible) and sol.result == dp.DPResult.missed_target
    assert np.isinf(float(sol.total_cost)) and float(sol.path_cost) == pytest.approx(3.0)


# --- chunked candidates, time blocks, policy-only memory --------------------------------------


def _smooth_problem():
    def model(x, u, e):
        nxt = x + jnp.array([u[0] * 0.3, u[1] * 0.2 - 0.05, 0.1 * (u[0] - u[1])]) + 0.01 * e
        cost = 1.0 + u[0] ** 2 + 0.5 * u[1] ** 2 + 0.1 * jnp.sum(x ** 2)
        return nxt, cost, jnp.abs(nxt[2]) < 0.9

    grids = (dp.UniformGrid(-1.0, 1.0, 9), jnp.linspace(-1.0, 1.0, 7), dp.UniformGrid(-1.0, 1.0, 5))
    controls = dp.product_grid(jnp.linspace(-1.0, 1.0, 5), jnp.linspace(-1.0, 1.0, 4))
    e = jnp.asarray(np.random.default_rng(3).normal(size=(12, 3)))
    target = (jnp.array([-0.3, -0.3, -1.0]), jnp.array([0.3, 0.3, 1.0]))
    return model, grids, controls, e, target


@pytest.mark.parametrize("method", METHODS)
def test_chunked_candidates_and_time_blocks_equal_one_pass(method):
    model, grids, controls, e, target = _smooth_problem()
    x0 = jnp.array([0.1, 0.2, 0.0])
    one = dp.dp_solve(model, grids, controls, e, target, x0, boundary=method, memory_mb=256.0)
    # 0.001 MB: controls evaluated a few at a time; 0.2 MB: blocks of a few steps
    for mb in (0.001, 0.2):
        other = dp.dp_solve(model, grids, controls, e, target, x0, boundary=method, memory_mb=mb)
        np.testing.assert_allclose(np.asarray(other.cost_to_go), np.asarray(one.cost_to_go), rtol=1e-14)
        np.testing.assert_array_equal(np.asarray(other.controls), np.asarray(one.controls))
    assert bool(one.feasible) or method == "strict"  # strict: conservative on this grid


def test_policy_only_is_small_and_solves_the_3_state_problem():
    model, grids, controls, e, target = _smooth_problem()
    x0 = jnp.array([0.1, 0.2, 0.0])
    full = dp.dp_solve(model, grids, controls, e, target, x0)
    pol = dp.dp_solve(model, grids, controls, e, target, x0, store="policy")
    assert pol.cost_to_go is None and pol.policy.dtype == jnp.uint8 and pol.policy.shape == (12, 9, 7, 5)
    assert bool(pol.feasible)
    assert float(pol.total_cost) <= 1.05 * float(full.total_cost)


def test_policy_only_stays_under_its_memory_bound():
    """21^3 nodes x 200 steps: the cost-to-go alone is 14.8 MB; with ``store="policy"`` the compiled
    program (outputs + temporaries) stays under the policy's 1.85 MB plus ``memory_mb`` plus 4 MB."""
    model, _, controls, _, target = _smooth_problem()
    grids = (dp.UniformGrid(-1.0, 1.0, 21),) * 3
    e = jnp.zeros((200, 3))
    n_nodes, n_steps, memory_mb = 21**3, 200, 2.0

    def compiled_bytes(store):
        f = jax.jit(lambda e: dp.dp_solve(model, grids, controls, e, target, jnp.zeros(3), store=store,
                                          memory_mb=memory_mb))
        m = f.lower(e).compile().memory_analysis()
        return m.output_size_in_bytes + m.temp_size_in_bytes

    policy, full = compiled_bytes("policy"), compiled_bytes("cost_to_go")
    assert policy <= n_nodes * n_steps + (memory_mb + 4) * 2**20
    assert full >= n_nodes * (n_steps + 1) * 8 > 2 * policy


# --- errors ----------------------------------------------------------------------------------


def test_bad_options_name_the_field():
    model, grids, controls, e, target = _smooth_problem()
    x0 = jnp.zeros(3)
    with pytest.raises(ValueError, match="boundary 'levelset'; allowed: 'strict', 'level_set', 'penalty'"):
        dp.dp_solve(model, grids, controls, e, target, x0, boundary="levelset")
    with pytest.raises(ValueError, match="store 'j'; allowed: 'cost_to_go' or 'policy'"):
        dp.dp_solve(model, grids, controls, e, target, x0, store="j")
    with pytest.raises(ValueError, match="Penalty.shape 'square'; allowed: 'rift' or 'linear'"):
        dp.Penalty(shape="square")
    with pytest.raises(ValueError, match="UniformGrid.n 1; allowed: an integer >= 2"):
        dp.UniformGrid(0.0, 1.0, 1)
    with pytest.raises(ValueError, match=r"controls has shape \(20,\); allowed: \(n_controls, control_dim\)"):
        dp.dp_solve(model, grids, controls[:, 0], e, target, x0)
    with pytest.raises(ValueError, match=r"state_grids\[1\] has shape \(1,\); allowed: a 1-D grid of >= 2 nodes"):
        dp.dp_solve(model, (grids[0], jnp.zeros(1), grids[2]), controls, e, target, x0)
