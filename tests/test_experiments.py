"""Every experiment script runs its cheapest path to the end, in a fresh process (slow: each
compiles what it runs). The benchmarks and reports take ``--smoke`` (a cycle or two instead of
random100, one repeat, tiny grids) where their real inputs are large; the others run with their
own smallest options. This checks that the scripts work on today's API, not their figures."""

import os
import pathlib
import subprocess
import sys

import pytest
from conftest import cache_folder_sharing_programs

ROOT = pathlib.Path(__file__).resolve().parents[1]

# script -> its cheapest path (arguments; "{tmp}" is a fresh folder)
SMOKE = {
    "bench_devices.py": ["--only", "compare", "--cycles", "nedc", "--strategies", "heuristic", "--repeat", "1"],
    "bench_ecms.py": ["--smoke"],
    "bench_generate.py": ["--smoke"],
    "bench_optimal.py": ["--smoke"],
    "bench_peers.py": ["--no-fresh", "--repeat", "1", "--repeat-one", "1"],  # without FASTSim: a skip
    "bench_previous.py": ["--smoke"],
    "bench_sdp.py": ["--smoke"],
    "bench_simulate.py": ["--smoke"],
    "calibration_report.py": ["--cycles", "nedc", "--only", "ecms", "--smoke", "--out", "{tmp}/cal.json"],
    "cycles_report.py": ["--smoke", "--out", "{tmp}"],
    "dp_examples.py": ["--smoke"],
    "dwell_dp_report.py": ["--smoke", "--out", "{tmp}/dwell.json"],
    "heuristic_assist_report.py": ["--smoke", "--out", "{tmp}/assist.json"],
    "launch_report.py": ["--smoke", "--json", "{tmp}/launch.json"],
    "ecms_report.py": ["--smoke", "--out", "{tmp}"],
    "generalisation_report.py": ["--smoke", "--out", "{tmp}/generalisation.json"],
    "results_tables.py": [str(ROOT / "docs" / "study")],
    "sdp_mlp_report.py": ["--smoke", "--out", "{tmp}/mlp.json"],
    "sdp_report.py": ["--smoke", "--out", "{tmp}"],
    "sensitivity.py": ["--only", "base"],
    "validation.py": ["--out", "{tmp}"],
}


def test_every_experiment_script_has_a_smoke_path():
    assert sorted(SMOKE) == sorted(p.name for p in (ROOT / "experiments").glob("*.py"))


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SMOKE))
def test_experiment_runs_its_cheapest_path(script, tmp_path):
    args = [a.format(tmp=tmp_path) for a in SMOKE[script]]
    env = dict(os.environ, PYTHONPATH=str(ROOT), HEVJAX_CACHE_DIR=cache_folder_sharing_programs(tmp_path / "cache"),
               MPLBACKEND="Agg")
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / script), *args], capture_output=True,
                         text=True, cwd=tmp_path, env=env, timeout=900)
    assert out.returncode == 0, f"{script} {args}: exit {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
