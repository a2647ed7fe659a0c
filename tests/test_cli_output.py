"""What the command gives a user besides numbers: --version, the provenance of every
JSON, progress bars only on a terminal, --csv and the library's records, --plot."""

import csv
import io
import json
import re

import numpy as np
import pytest

import hevjax
from hevjax._cli import main

BAR = re.compile(r"\r|\u2588|\d+/\d+ \[\d\d:\d\d<")  # tqdm's carriage returns, blocks and "n/N [00:01<00:02"


def test_version_is_the_package_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"hevjax {hevjax.__version__}"
    assert hevjax.__version__ == version("hevjax")


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """``compare`` of thermal and heuristic on NEDC and UDDS with --json, --csv and --plot, stderr
    a file (not a terminal)."""
    import contextlib

    d = tmp_path_factory.mktemp("compare")
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["compare", "--strategies", "thermal,heuristic", "--cycles", "nedc,udds", "--json",
                     str(d / "r.json"), "--csv", str(d / "r.csv"), "--plot", str(d / "run.png"), "--plot-cycle",
                     "udds", "--allow-infeasible"])
    return code, d, err.getvalue()


def test_off_a_terminal_progress_is_lines_without_bars(compared):
    code, _, err = compared
    assert code == 0
    assert "[1/2] thermal" in err and "[2/2] heuristic" in err
    assert not BAR.search(err)


def test_quiet_prints_nothing_on_stderr(capsys, monkeypatch):
    monkeypatch.setenv("HEVJAX_PROGRESS", "bars")  # even where bars are forced
    assert main(["simulate", "--strategy", "heuristic", "--cycles", "nedc", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_the_command_draws_its_bars_where_asked(capsys, monkeypatch):
    """``HEVJAX_PROGRESS=bars`` (as on a terminal): the bar over the strategies, with its total
    and the elapsed and remaining time, and the phase lines printed above it."""
    monkeypatch.setenv("HEVJAX_PROGRESS", "bars")
    assert main(["simulate", "--strategy", "heuristic", "--cycles", "nedc"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"2 strategies: 100%.*2/2 \[\d\d:\d\d<\d\d:\d\d", err)
    assert "[1/2] heuristic: simulating ...\n" in err


def test_on_a_terminal_a_bar_per_phase_shows_its_total_and_the_time_left():
    from hevjax._progress import Reporter

    stream = io.StringIO()
    rep = Reporter(stream=stream, bars=True, interval=0.0)
    with rep.bar("3 strategies", total=3, unit="strategy", leave=True) as outer:
        for i in range(3):
            with rep.bar("pmp: co-state bisection steps") as inner:
                inner.feed(4, 32)  # a library callback's (done, total)
                inner.feed("policy iteration 2, cost improvement 1e-3 kg")
            rep.line(f"  [{i + 1}/3] done")
            outer.update(i + 1)
    text = stream.getvalue()
    assert "3 strategies" in text and "3/3 [" in text and "<" in text  # total, elapsed<remaining
    assert "pmp: co-state bisection steps" in text and "/32 [" in text
    assert "  [3/3] done\n" in text
    plain = io.StringIO()
    rep = Reporter(stream=plain, bars=False)
    with rep.bar("x", total=3) as b:
        b.feed(1, 3)
    rep.line("a phase")
    assert plain.getvalue() == "a phase\n"


def test_progress_mode_from_the_environment_is_checked(monkeypatch):
    from hevjax._progress import bars_wanted

    monkeypatch.setenv("HEVJAX_PROGRESS", "lines")
    assert not bars_wanted(io.StringIO())
    monkeypatch.setenv("HEVJAX_PROGRESS", "fancy")
    with pytest.raises(ValueError, match="HEVJAX_PROGRESS='fancy'; allowed: auto, bars, lines"):
        bars_wanted(io.StringIO())


def test_every_json_holds_the_version_and_the_fingerprints(compared, tmp_path, capsys):
    _, d, _ = compared
    params = hevjax.load_vehicle()
    expected = dict(hevjax_version=hevjax.__version__, vehicle_fingerprint=hevjax.fingerprint(params),
                    strategy_config_fingerprint=hevjax.spec_fingerprint(hevjax.load_strategy_config()))
    run = json.loads((d / "r.json").read_text())
    assert list(run)[0] == "provenance"
    assert expected.items() <= run["provenance"].items()
    assert main(["calibrate", "ecms", "--cycles", "nedc", "--s0", "2.9", "--kp", "3", "--psi", "0", "--json",
                 str(tmp_path / "c.json"), "--quiet"]) == 0
    cal = json.loads((tmp_path / "c.json").read_text())["provenance"]
    capsys.readouterr()  # the calibration's table
    assert cal["vehicle_fingerprint"] == expected["vehicle_fingerprint"] and "strategy_config_fingerprint" not in cal
    for argv in (["cycles", "list"], ["cache", "info"]):  # no vehicle: the version
        assert main(argv + ["--json", "-"]) == 0
        assert json.loads(capsys.readouterr().out)["provenance"]["hevjax_version"] == hevjax.__version__


def test_csv_has_a_row_per_strategy_and_cycle_with_the_figures_of_the_json(compared):
    _, d, _ = compared
    rows = list(csv.DictReader((d / "r.csv").read_text().splitlines()))
    strategies = json.loads((d / "r.json").read_text())["strategies"]
    assert [(r["strategy"], r["cycle"]) for r in rows] == [
        (s, c) for s in ("thermal", "heuristic") for c in ("nedc", "udds")]
    for r in rows:
        per = strategies[r["strategy"]]["per_cycle"][r["cycle"]]
        for key in ("fuel_g", "fuel_l_per_100km_corrected", "distance_km", "duration_s", "soc_final"):
            assert float(r[key]) == per[key]  # floats written exactly
        assert r["feasible"] == str(per["feasible"]) and r["kind"] == per["kind"]
        assert r["infeasible_reasons"] == "; ".join(per["infeasible_reasons"])


def test_summary_records_are_flat_and_carry_per_cycle_settings():
    params = hevjax.load_vehicle()
    cycles = [hevjax.load_cycle("nedc"), hevjax.load_cycle("udds")]
    s = hevjax.run_strategy(params, hevjax.Thermal(), cycles, name="thermal",
                            info=dict(kp=3.0, costate=[-0.5, -0.6], grid=[1, 2, 3]))
    records = s.to_records()
    assert [r["cycle"] for r in records] == ["nedc", "udds"]
    assert [r["costate"] for r in records] == [-0.5, -0.6] and records[0]["kp"] == 3.0
    assert "grid" not in records[0]  # neither a scalar nor one value per cycle
    assert all(not isinstance(v, (dict, list)) for r in records for v in r.values())
    assert records[1]["fuel_g"] == s.per_cycle["udds"]["fuel_g"]


def test_plot_writes_the_run_and_the_operating_points(compared):
    _, d, _ = compared
    for name in ("run.png", "run_points.png"):
        assert (d / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_functions_return_figures_with_the_named_panels():
    import jax.numpy as jnp

    params = hevjax.load_vehicle()
    cycle = hevjax.load_cycle("nedc")
    batch = hevjax.batch_cycles([cycle])
    trajectories = {name: hevjax.simulate(params, ctrl, batch, trajectory=True).trajectory
                    for name, ctrl in (("thermal", hevjax.Thermal()),
                                       ("ecms", hevjax.ECMS(s0=jnp.asarray(2.9), kp=jnp.asarray(3.0),
                                                            psi=jnp.asarray(0.0))))}
    fig = hevjax.plot.trajectory(trajectories, cycle)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == [f"{n}: {p}" for n in ("thermal", "ecms") for p in hevjax.plot.TRAJECTORY_PANELS]
    soc_line = fig.axes[1].lines[0].get_ydata()
    assert np.allclose(soc_line, 100 * np.asarray(trajectories["thermal"].soc[0])[: cycle.n_steps])
    points = hevjax.plot.operating_points(trajectories, params, cycle=cycle)
    assert [ax.get_title() for ax in points.axes[:2]] == ["thermal", "ecms"]
    assert points.axes[0].collections  # the BSFC contours and the points
    with pytest.raises(ValueError, match="at least one strategy"):
        hevjax.plot.trajectory({}, cycle)


@pytest.mark.slow  # 20-35 s: out of the default run, which must stay well inside CI's 30 minutes
def test_simulate_plot_of_ecms_on_wltc(tmp_path):
    """The issue's command: ``hevjax simulate --strategy ecms --cycles wltc_class3b --plot run.png``."""
    png = tmp_path / "run.png"
    assert main(["simulate", "--strategy", "ecms", "--cycles", "wltc_class3b", "--plot", str(png), "--quiet"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "run_points.png").stat().st_size > 1000


def test_plot_options_are_checked(capsys):
    assert main(["simulate", "--cycles", "nedc", "--plot-cycle", "nedc"]) == 2
    assert "--plot-cycle 'nedc' without --plot" in capsys.readouterr().err
    assert main(["simulate", "--cycles", "nedc", "--plot", "/tmp/x.png", "--plot-cycle", "udds"]) == 2
    assert "--plot-cycle 'udds'; allowed: a cycle of the run: nedc" in capsys.readouterr().err


@pytest.mark.slow  # two cold subprocess runs
def test_a_warm_compare_says_its_work_came_from_the_cache(tmp_path):
    """Two runs of the command in one cache folder: the first says what it computed and compiled, the
    second that the co-states and the programs came from the cache, with no word of compiling."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, HEVJAX_CACHE_DIR=str(tmp_path / "cache"), HEVJAX_COMPILATION_CACHE="1",
               HEVJAX_PROGRESS="lines")
    argv = [sys.executable, "-m", "hevjax", "compare", "--strategies", "thermal,pmp", "--cycles", "nedc"]
    first, second = (subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
                     for _ in range(2))
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    assert "the co-states computed in" in first.stderr and "compiled" in first.stderr
    assert "the co-states from the cache" in second.stderr and "loaded from the cache" in second.stderr
    for word in ("first use", "compiling", "compiled", "computed"):
        assert word not in second.stderr, second.stderr
