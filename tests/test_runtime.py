"""Process settings made at import (hevjax._runtime): XLA:CPU's small-loop gate in XLA_FLAGS,
never overriding the user's value, switched off by HEVJAX_XLA_TUNING=0, with results bit for
bit those without it; the import-time objects frozen out of the garbage collector's reach."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import hevjax
from hevjax import _runtime

OPTION = "xla_cpu_small_while_loop_byte_threshold"


@pytest.mark.parametrize("flags, expected", [
    ("", f"--xla_backend_extra_options={OPTION}=100000"),
    ("--xla_force_host_platform_device_count=2",
     f"--xla_force_host_platform_device_count=2 --xla_backend_extra_options={OPTION}=100000"),
    ("--xla_backend_extra_options=foo=1 --a=b", f"--xla_backend_extra_options=foo=1,{OPTION}=100000 --a=b"),
    (f"--xla_backend_extra_options={OPTION}=0", f"--xla_backend_extra_options={OPTION}=0"),  # the user's value
])
def test_small_loop_option_is_added_once(flags, expected):
    assert _runtime.xla_flags_with_small_loops(flags) == expected


def test_configure_sets_the_gate_unless_switched_off_or_too_late(monkeypatch):
    # no computation here: XLA_FLAGS is only set and read back (the backend's start is patched)
    flags = "--xla_cpu_enable_fast_math=false"
    monkeypatch.setenv("XLA_FLAGS", flags)
    monkeypatch.setattr(_runtime, "backend_started", lambda: False)
    monkeypatch.setenv("HEVJAX_XLA_TUNING", "0")
    assert not _runtime.configure_xla_cpu() and os.environ["XLA_FLAGS"] == flags
    monkeypatch.delenv("HEVJAX_XLA_TUNING")
    monkeypatch.setattr(_runtime, "backend_started", lambda: True)  # JAX has computed: too late
    assert not _runtime.configure_xla_cpu() and os.environ["XLA_FLAGS"] == flags
    monkeypatch.setattr(_runtime, "backend_started", lambda: False)
    assert _runtime.configure_xla_cpu() and os.environ["XLA_FLAGS"] == _runtime.xla_flags_with_small_loops(flags)
    assert not _runtime.configure_xla_cpu()  # once


def test_backend_started_sees_a_computation():
    jax.numpy.zeros(1).block_until_ready()
    assert _runtime.backend_started()


_CHILD = """
import json, os, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import hevjax
params = hevjax.load_vehicle()
c = hevjax.load_cycle("nycc")
batch = hevjax.batch_cycles([c])
out = {"flags": os.environ.get("XLA_FLAGS", ""), "frozen": __import__("gc").get_freeze_count()}
for name, ctrl in [("heuristic", hevjax.Heuristic.from_config()),
                   ("ecms", hevjax.ECMS(s0=jax.numpy.asarray(2.9), kp=jax.numpy.asarray(3.0),
                                        psi=jax.numpy.asarray(5e-4), n_torques=11))]:
    s = hevjax.simulate(params, ctrl, batch).summary
    out[name] = [float(np.asarray(x)[0]).hex() for x in (s.fuel, s.soc_final, s.soc_min, s.engine_events)]
print(json.dumps(out))
"""


def _child(**env):
    full = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "HEVJAX_XLA_TUNING", "HEVJAX_GC_FREEZE")}
    full.update(env)
    p = subprocess.run([sys.executable, "-c", _CHILD], env=full, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # 20-35 s: out of the default run, which must stay well inside CI's 30 minutes
def test_small_loops_change_no_result_bit_and_switches_are_honoured():
    tuned = _child()
    plain = _child(HEVJAX_XLA_TUNING="0", HEVJAX_GC_FREEZE="0")
    assert OPTION in tuned["flags"] and OPTION not in plain["flags"]
    assert tuned["frozen"] > 10_000 and plain["frozen"] == 0
    assert tuned["heuristic"] == plain["heuristic"] and tuned["ecms"] == plain["ecms"]


def test_this_session_froze_the_import():
    import gc

    assert gc.get_freeze_count() > 0 or os.environ.get("HEVJAX_GC_FREEZE") == "0"
    assert np.isfinite(float(hevjax.load_vehicle().time_step))
