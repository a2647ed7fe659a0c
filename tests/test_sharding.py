"""Sweeps and batches across devices (hevjax._sharding): the padding helpers in-process (one
device), and sharded runs against single-device runs in a subprocess with two forced host
devices (this process has already initialised JAX with one)."""

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hevjax
from hevjax import _sharding
from hevjax._simulate import _simulate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _short(names, steps):
    return [hevjax.Cycle(name=c.name, speed=c.speed[: steps + 1], slope=c.slope[: steps + 1])
            for c in hevjax.load_cycles(names)]


def test_padding_helpers_one_device():
    assert _sharding.padded_size(3, 2) == 4 and _sharding.padded_size(4, 2) == 4 and _sharding.padded_size(1, 1) == 1
    with pytest.raises(ValueError, match="allowed: both >= 1"):
        _sharding.padded_size(0, 2)
    batch = hevjax.batch_cycles(_short("nedc,artemis_urban,udds", 50))
    padded = _sharding.pad_cycles(batch, 4)
    assert padded.speed.shape == (4, 51) and padded.n_steps.tolist() == [50, 50, 50, 0]
    np.testing.assert_array_equal(padded.speed[3], batch.speed[2])
    assert _sharding.pad_cycles(batch, 3) is batch
    ctrl = hevjax.stack_controllers([hevjax.ECMS(s0=jnp.asarray(3.0), kp=jnp.asarray(k), psi=jnp.asarray(0.0))
                                     for k in (1.0, 2.0, 3.0)])
    assert _sharding.leading_size(ctrl) == 3
    p = _sharding.pad_leading(ctrl, 4)
    assert p.kp.tolist() == [1.0, 2.0, 3.0, 3.0] and p.n_torques == ctrl.n_torques
    assert _sharding.unpad(p, 3).kp.tolist() == [1.0, 2.0, 3.0]
    tree = dict(a=jnp.arange(8).reshape(2, 4), b=jnp.asarray(1.0))
    assert _sharding.unpad(tree, 3, axis=1)["a"].tolist() == [[0, 1, 2], [4, 5, 6]]
    mesh = _sharding.device_mesh()
    assert mesh.axis_names == ("batch",) and mesh.size == jax.device_count()
    placed = _sharding.shard_leading(tree, mesh)
    assert _sharding.describe(placed["a"])["spec"] == "P('batch',)"
    assert _sharding.describe(placed["b"])["spec"] == "P()"
    assert _sharding.resolve_devices(1) == jax.devices()[:1]
    for bad in (0, 99, [], "gpu", True):
        with pytest.raises(ValueError, match="allowed"):
            _sharding.resolve_devices(bad)


def test_per_shard_runs_a_function_on_each_shard_one_device():
    mesh = _sharding.device_mesh(1)
    x, w = jnp.arange(6.0).reshape(3, 2), jnp.asarray([1.0, 10.0])
    # a partial sum per shard (leading axis 1), a per-row value, a static output passed through
    part, rows, tag = _sharding.per_shard(lambda a, b, name: ((a @ b).sum(keepdims=True), a @ b, name), mesh,
                                          (True, False, False), x, w, "static")
    assert part.tolist() == [float((x @ w).sum())] and rows.tolist() == (x @ w).tolist() and tag == "static"
    with pytest.raises(ValueError, match="2 split flags for 3 arguments; allowed: one per argument"):
        _sharding.per_shard(lambda a, b, c: a, mesh, (True, False), x, w, 1)


def test_one_device_runs_unsharded_with_no_extra_compilation(params):
    assert jax.device_count() == 1  # the test process: the sharded runs are in the subprocess below
    assert _sharding.sharding_mesh(None, params) is None
    cycles = hevjax.batch_cycles(_short("nedc,artemis_urban,udds", 60))
    before = _simulate.plain._cached._cache_size() if hasattr(_simulate.plain, "_cached") else None
    a = hevjax.simulate(params, hevjax.Thermal(), cycles).summary
    b = hevjax.simulate(params, hevjax.Thermal(), cycles, devices=1).summary
    assert a.fuel.shape == (3,)  # no padding
    np.testing.assert_array_equal(a.fuel, b.fuel)
    if before is not None:
        assert _simulate.plain._cached._cache_size() <= before + 1


SCRIPT = textwrap.dedent(r"""
    import json, sys, time
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import hevjax
    from hevjax import _sharding
    from hevjax._study import calibrate_ecms

    def short(names, steps):
        return [hevjax.Cycle(name=c.name, speed=c.speed[: steps + 1], slope=c.slope[: steps + 1])
                for c in hevjax.load_cycles(names)]

    def maxdiff(a, b):  # largest relative difference over two JSON-like trees (numbers; others equal)
        if isinstance(a, hevjax.Result):
            a, b = a.to_json(), b.to_json()
        if isinstance(a, dict):
            assert a.keys() == b.keys(), (a.keys(), b.keys())
            return max([maxdiff(a[k], b[k]) for k in a if k != "wall_s"], default=0.0)
        if isinstance(a, (list, tuple)):
            assert len(a) == len(b)
            return max([maxdiff(x, y) for x, y in zip(a, b)], default=0.0)
        if isinstance(a, (int, float)) and not isinstance(a, bool) and a is not None:
            return float(abs(a - b) / max(1.0, abs(a))) if np.isfinite(a) or np.isfinite(b) else 0.0
        assert a == b, (a, b)
        return 0.0

    def summary_diff(s, t):
        # Largest difference over two pytrees of arrays, relative to max(1, |value|) and, for a
        # trajectory field (2-D), to max(1, the field's largest |value| on its cycle): a value that
        # crosses zero (a motor power of a few W in a field of 10 kW) has the rounding of the field's
        # scale (one ulp of 1e4 W is 2e-12 W), whichever program vectorised it.
        diffs = []
        for x, y in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(t), strict=True):
            x, y = np.asarray(x, float), np.asarray(y, float)
            assert x.shape == y.shape, (x.shape, y.shape)
            scale = np.abs(x) if x.ndim < 2 else np.max(np.abs(x), axis=-1, keepdims=True, initial=0.0)
            diffs.append(float(np.max(np.abs(x - y) / np.maximum(1.0, scale), initial=0.0)))
        return max(diffs)

    out = dict(device_count=jax.device_count(), x64=bool(jax.config.jax_enable_x64))
    params = hevjax.load_vehicle()
    cycles = short("nedc,artemis_urban,udds", 150)
    t0 = time.perf_counter()
    lap = lambda what: print(f"{what}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)

    # a 1 x 3 ECMS sweep: sharded over the sweep axis (3 settings >= 2 devices, padded to 4)
    one = calibrate_ecms(params, cycles, [3.0], [0.0, 2.5e-4, 1e-3], s0=2.973, soc_offsets=(), devices=1)
    two = calibrate_ecms(params, cycles, [3.0], [0.0, 2.5e-4, 1e-3], s0=2.973, soc_offsets=())
    out["ecms_psi"] = [r["psi_kg_per_event"] for r in two]
    out["ecms_events"] = [r["engine_events_per_min"] for r in two]
    out["ecms_maxdiff"] = maxdiff(one, two)
    lap("ecms")

    # 3 cycles (odd: one dummy cycle) over the cycle axis, with trajectories
    batch = hevjax.batch_cycles(cycles)
    h = hevjax.Heuristic.from_config()
    a = hevjax.simulate(params, h, batch, trajectory=True, devices=1)
    b = hevjax.simulate(params, h, batch, trajectory=True)
    out["simulate_shape"] = list(b.summary.fuel.shape) + list(b.trajectory.fuel.shape)
    out["simulate_maxdiff"] = max(summary_diff(a.summary, b.summary), summary_diff(a.trajectory, b.trajectory),
                                  summary_diff(a.mask, b.mask))
    lap("simulate")

    # per-cycle controllers (padding repeats the last one) and per-cycle initial SOCs
    pmp = hevjax.PMP(costate=jnp.asarray([-0.5, -0.8, -0.6]))
    socs = jnp.asarray([0.5, 0.55, 0.45])
    out["per_cycle_maxdiff"] = summary_diff(
        hevjax.simulate_per_cycle(params, pmp, batch, initial_soc=socs, devices=1).summary,
        hevjax.simulate_per_cycle(params, pmp, batch, initial_soc=socs).summary)
    lap("per cycle")

    # a sweep of 1 setting (< 2 devices) goes over the cycle axis; against the 1-device 3-setting sweep
    single = calibrate_ecms(params, cycles, [3.0], [2.5e-4], s0=2.973, soc_offsets=())
    out["sweep_cycle_axis_maxdiff"] = maxdiff(one[1], single[0])
    out["initial_soc_maxdiff"] = summary_diff(
        hevjax.simulate_initial_soc(params, hevjax.Thermal(), batch, np.asarray([0.45, 0.5, 0.55]), devices=1).summary,
        hevjax.simulate_initial_soc(params, hevjax.Thermal(), batch, np.asarray([0.45, 0.5, 0.55])).summary)
    lap("sweep over cycles, initial SOCs")

    # the gradient calibration: relaxed value-and-gradient over the cycle axis, then the exact judge
    kw = dict(s0=2.973, s0_reference=2.973, outer_iterations=1, inner_steps=2, max_restorations=0)
    g1 = hevjax.calibrate_ecms_gradient(params, cycles, devices=1, **kw)
    g2 = hevjax.calibrate_ecms_gradient(params, cycles, **kw)
    out["gradient_maxdiff"] = maxdiff(dict(z=[g1.s0, g1.kp, g1.psi], history=g1.history, exact=g1.exact),
                                      dict(z=[g2.s0, g2.kp, g2.psi], history=g2.history, exact=g2.exact))
    lap("gradient calibration")

    # placement: an even batch comes back split over both devices, and it has the shape and the
    # placement of the padded odd batch above: no new compilation
    from hevjax._simulate import _simulate
    n0 = _simulate.plain._cached._cache_size()
    s4 = hevjax.simulate(params, h, hevjax.batch_cycles(cycles[::-1] + cycles[:1]), trajectory=True).summary
    out["recompiled"] = _simulate.plain._cached._cache_size() - n0
    out["even_fuel_sharding"] = _sharding.describe(s4.fuel)
    placed = _sharding.shard_leading(_sharding.pad_cycles(batch, 4), _sharding.device_mesh())
    out["padded_input_sharding"] = _sharding.describe(placed.speed)
    # compared on the host: indexing a sharded array on the devices is an all-gather
    out["even_fuel_maxdiff"] = summary_diff(np.asarray(s4.fuel)[:3], np.asarray(b.summary.fuel)[::-1])
    lap("done")
    print("RESULT " + json.dumps(out))
""")


COLLECTIVES = re.compile(r"\b(all-gather|all-reduce|collective-permute|all-to-all|reduce-scatter|"
                         r"collective-broadcast|ragged-all-to-all)(-start)?\(")


def _run_script(dump=None, timeout=300):
    """The SCRIPT in a subprocess with two forced host devices; its RESULT. ``dump``: a folder for
    XLA's dump of every compiled program (after optimisation, as text)."""
    flags = "--xla_force_host_platform_device_count=2"
    if dump is not None:
        flags += f" --xla_dump_to={dump} --xla_dump_hlo_as_text"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def sharded_collectives(dump) -> tuple[dict, int]:
    """``({program: [collective, ...]}, count)`` over the programs in an XLA dump folder that were
    compiled for both devices (``num_partitions=2``)."""
    found, programs = {}, 0
    for name in sorted(os.listdir(dump)):
        if not name.endswith(".cpu_after_optimizations.txt"):
            continue
        with open(os.path.join(dump, name)) as fh:
            text = fh.read()
        if "num_partitions=2" not in text.split("\n", 1)[0]:
            continue
        programs += 1
        ops = sorted({m.group(1) for m in COLLECTIVES.finditer(text)})
        if ops:
            found[name.split(".")[1]] = ops
    return found, programs


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    dump = tmp_path_factory.mktemp("xla_dump")
    out = _run_script(dump)
    out["collectives"], out["sharded_programs"] = sharded_collectives(dump)
    shutil.rmtree(dump, ignore_errors=True)  # about 100 MB of HLO, LLVM IR and objects
    return out


@pytest.mark.slow  # the two-device subprocess: about 3 minutes of programs of its own
def test_two_forced_host_devices(two_devices):
    assert two_devices["device_count"] == 2 and two_devices["x64"]


@pytest.mark.slow  # the two-device subprocess: about 3 minutes of programs of its own
def test_sharded_ecms_sweep_equals_one_device(two_devices):
    assert two_devices["ecms_psi"] == [0.0, 2.5e-4, 1e-3]  # in order, the padded setting dropped
    events = two_devices["ecms_events"]
    assert events[0] > events[1] > events[2]  # the settings differ: a mix-up would show
    assert two_devices["ecms_maxdiff"] <= 1e-12


@pytest.mark.slow  # the two-device subprocess: about 3 minutes of programs of its own
def test_odd_cycle_batch_sharded_equals_one_device(two_devices):
    assert two_devices["simulate_shape"] == [3, 3, 150]  # the dummy cycle is dropped
    assert two_devices["simulate_maxdiff"] <= 1e-12  # rows in the order of the cycles
    assert two_devices["per_cycle_maxdiff"] <= 1e-12
    assert two_devices["sweep_cycle_axis_maxdiff"] <= 1e-12
    assert two_devices["initial_soc_maxdiff"] <= 1e-12


@pytest.mark.slow  # the two-device subprocess: about 3 minutes of programs of its own
def test_sharded_gradient_calibration_equals_one_device(two_devices):
    assert two_devices["gradient_maxdiff"] <= 1e-10


@pytest.mark.slow  # the two-device subprocess: about 3 minutes of programs of its own
def test_output_is_sharded_and_compiles_once(two_devices):
    assert two_devices["even_fuel_sharding"] == dict(devices=2, spec="P('batch',)")
    assert two_devices["padded_input_sharding"] == dict(devices=2, spec="P('batch',)")
    assert two_devices["recompiled"] == 0
    assert two_devices["even_fuel_maxdiff"] <= 1e-12


@pytest.mark.slow  # the two-device subprocess: about 3 minutes of programs of its own
def test_no_sharded_program_holds_a_collective(two_devices):
    # every program compiled for both devices, the simulators, the sweeps, the initial-SOC runs, the
    # gradient's value-and-gradient and the small operations on their results: none waits on the
    # other device (XLA:CPU aborts a collective starved for 40 s on a busy machine)
    programs = two_devices["sharded_programs"]
    assert programs >= 6, programs  # the dump was read: at least the sharded runs above
    assert two_devices["collectives"] == {}


def _spinner():
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@pytest.mark.study  # 3.5 min: two spinning processes take the cores of the whole run
def test_sharded_runs_equal_one_device_with_two_busy_processes_beside_them():
    spinners = [_spinner(), _spinner()]
    try:
        out = _run_script(timeout=900)
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    for key in ("ecms_maxdiff", "simulate_maxdiff", "per_cycle_maxdiff", "sweep_cycle_axis_maxdiff",
                "initial_soc_maxdiff", "even_fuel_maxdiff"):
        assert out[key] <= 1e-12, (key, out[key])
    assert out["gradient_maxdiff"] <= 1e-10
