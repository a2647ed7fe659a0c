"""The compile budget of the core runners: a second call with other values (vehicle, settings,
cycles of the same lane layout) traces and compiles nothing. A static or shape that leaks into a
program (a float made static, a shape that follows the cycle set) fails these tests, and the
count of programs a standard ``compare`` compiles is printed and bounded."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from conftest import N_SOC, N_TORQUES, SHORT_PAIR, compile_counts, record_figure

OTHER_PAIR = "artemis_rural,udds"  # the lane layout of SHORT_PAIR (one 1400-step lane per part)


class Budget:
    """The traces and XLA compilations (programs from the compilation cache included) of a block."""

    def __enter__(self):
        self._start = compile_counts()
        return self

    def __exit__(self, *exc):
        end = compile_counts()
        self.traces = end["traces"] - self._start["traces"]
        self.compiles = end["backend"] - self._start["backend"]
        return False

    def assert_none(self, what):
        assert (self.traces, self.compiles) == (0, 0), (
            f"{what}: {self.traces} traces and {self.compiles} compilations on a second call of the same shapes "
            f"and statics (a static value or a shape leaks into the program)")


def _heavier(params):
    return eqx.tree_at(lambda p: p.chassis.mass, params, params.chassis.mass + 150.0)


@pytest.fixture(scope="module")
def other_pair():
    return hevjax.load_cycles(OTHER_PAIR)


@pytest.mark.parametrize("controller", [
    pytest.param(lambda s: hevjax.Thermal(), id="thermal"),
    pytest.param(lambda s: hevjax.ECMS(s0=jnp.asarray(s), kp=jnp.asarray(1.0), psi=jnp.asarray(0.0),
                                       n_torques=N_TORQUES), id="ecms"),
])
def test_simulate_compiles_once(params, short_pair, other_pair, controller):
    hevjax.simulate_cycles(params, controller(2.5), short_pair)
    heavier, other = _heavier(params), controller(2.7)
    with Budget() as b:
        s = hevjax.simulate_cycles(heavier, other, other_pair)
    b.assert_none("simulate_cycles")
    assert np.all(np.isfinite(np.asarray(s.fuel)))


def test_sweep_compiles_once(params, short_pair, other_pair):
    def sweep(values):
        return hevjax.stack_controllers([hevjax.ECMS(s0=jnp.asarray(v), kp=jnp.asarray(1.0), psi=jnp.asarray(0.0),
                                                     n_torques=N_TORQUES) for v in values])

    hevjax.simulate_cycles(params, sweep([2.3, 2.5, 2.7]), short_pair, runner=hevjax.simulate_sweep)
    other = sweep([2.4, 2.6, 2.8])
    with Budget() as b:
        s = hevjax.simulate_cycles(params, other, other_pair, runner=hevjax.simulate_sweep)
    b.assert_none("the ECMS gain sweep")
    assert np.asarray(s.fuel).shape == (3, 2)


def test_pmp_bisection_compiles_once(params, short_pair, other_pair):
    hevjax.pmp_solve(params, short_pair, n_torques=N_TORQUES, iterations=3)
    heavier = _heavier(params)
    with Budget() as b:
        sol = hevjax.pmp_solve(heavier, other_pair, n_torques=N_TORQUES, iterations=3)
    b.assert_none("the PMP co-state bisection")
    assert sol.costate.shape == (2,)


def test_dp_compiles_once(params):
    first, second = hevjax.load_cycle("nedc"), hevjax.load_cycle("artemis_rural")  # one 1200-step bucket
    hevjax.dp_solve_cycles(params, [first], n_soc=N_SOC, n_torques=N_TORQUES, refine_infeasible=False)
    heavier = _heavier(params)
    with Budget() as b:
        hevjax.dp_solve_cycles(heavier, [second], n_soc=N_SOC, n_torques=N_TORQUES, refine_infeasible=False)
    b.assert_none("the vehicle DP")


def test_sdp_solve_compiles_once(params):
    from hevjax.strategies._sdp import SDPGrid

    grid = SDPGrid(soc=jnp.linspace(0.3, 0.7, 9), speed=jnp.linspace(0.0, 30.0, 7), acceleration=jnp.linspace(-2.0, 2.0, 5))
    model = hevjax.reference_driver_model()
    hevjax.sdp_solve(params, model, grid, alpha=10.0, beta=5e-4, n_torques=N_TORQUES, max_iterations=5)
    seen = []
    with Budget() as b:
        hevjax.sdp_solve(params, model, grid, alpha=3.0, beta=1e-3, n_torques=N_TORQUES, max_iterations=5,
                         progress=lambda it, improvement: seen.append(it))
        hevjax.sdp_solve(params, model, grid, alpha=4.0, beta=1e-3, n_torques=N_TORQUES, max_iterations=5,
                         progress=lambda it, improvement: seen.append(it))
    assert seen
    assert b.traces <= 2 and b.compiles <= 2, (b.traces, b.compiles)  # the progress callback: one program more


def test_standard_compare_compile_count(tmp_path, capsys):
    """``hevjax compare`` of the four online strategies and PMP on the standard pair: what it
    compiles the first time (printed, and bounded), and nothing at all the second time."""
    from hevjax._cli import main

    argv = ["compare", "--strategies", "thermal,heuristic,ecms,pmp", "--cycles", SHORT_PAIR, "--quiet",
            "--json", str(tmp_path / "r.json")]
    with Budget() as first:
        assert main(argv) == 0
    with Budget() as second:
        assert main(argv) == 0
    record_figure("compare_first", f"{first.traces} traces, {first.compiles} compilations")
    print(f"hevjax compare {' '.join(argv[1:5])}: {first.traces} traces and {first.compiles} compilations; "
          f"again: {second.traces} and {second.compiles}")
    assert first.compiles <= 80, first.compiles
    second.assert_none("a second compare in the same process")
