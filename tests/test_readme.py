"""The README as a user meets it: its library example runs from any folder, and every command it
shows exits 0 on the shipped data (the quick ones here, the long ones in the slow set, those of 5
minutes or more, the study among them, in the study set)."""

import os
import pathlib
import re
import shlex
import subprocess
import sys

import pytest

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"

# the commands that finish in seconds (no off-line solve, one short cycle): the default test run
QUICK = ("hevjax --version", "hevjax cycles list", "hevjax simulate --strategy thermal --cycles wltc_class3b")
# the commands of 5 minutes or more on 2 cores (the study; the gradient calibrations on random100, 5
# and 9 minutes at the tests' optimisation level): the study set
STUDY = ("hevjax reproduce", "hevjax calibrate heuristic", "hevjax calibrate ecms --method gradient")


def readme_commands() -> list[str]:
    """Every ``hevjax ...`` line of the README's bash blocks, without its comment."""
    text = README.read_text()
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("hevjax"):
                lines.append(line)
    return lines


def _params():
    out = []
    for command in readme_commands():
        quick = command.startswith(QUICK)
        mark = () if quick else pytest.mark.study if command.startswith(STUDY) else pytest.mark.slow
        out.append(pytest.param(command, id=command[:70], marks=mark))
    return out


def test_the_readme_shows_the_main_commands():
    commands = readme_commands()
    assert "hevjax compare" in commands
    assert any(c.startswith("hevjax compare --strategies thermal,pmp --cycles wltc_class3b,nycc") for c in commands)
    assert sum(c.startswith(QUICK) for c in commands) >= 3


@pytest.mark.parametrize("command", _params())
def test_readme_command_exits_0(command, tmp_path):
    """Run as written, from an empty folder (its output files land there), with the test run's cache."""
    argv = [sys.executable, "-m", "hevjax", *shlex.split(command)[1:]]
    env = dict(os.environ, HEVJAX_PROGRESS="lines")
    done = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=7200)
    assert done.returncode == 0, f"{command}: exit {done.returncode}\n{done.stderr[-3000:]}"


@pytest.mark.slow  # about 80 s of programs of its own; the README's quick commands run in the fast set
def test_readme_library_example_runs_from_another_folder(tmp_path, monkeypatch, capsys):
    """The Python blocks, in order and in one namespace as a reader would paste them, from a folder
    that is not the checkout; their comments say what they print."""
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 2
    namespace = {}
    for block in blocks:
        exec(compile(block, "<README example>", "exec"), namespace)
    out = capsys.readouterr().out
    assert out.strip()
    # "engine off + 41 grid torques + the exact-demand torque": 43 candidates
    assert namespace["candidates"].engine_torque.shape == (43,)
    assert namespace["result"].fuel.shape == (43,)
