"""The house rules that keep the package easy to change: experiments call the public API only,
and every experiment script imports."""

import ast
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted((ROOT / "experiments").glob("*.py"))


def _private_uses(path) -> list:
    """``hevjax._x`` imports and attribute reads in ``path`` (line, text)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module.startswith("hevjax._") or node.module.startswith("hevjax.study._"):
                out.append((node.lineno, f"from {node.module} import ..."))
            elif node.module.startswith("hevjax"):
                out += [(node.lineno, f"from {node.module} import {a.name}") for a in node.names
                        if a.name.startswith("_")]
        elif isinstance(node, ast.Import):
            out += [(node.lineno, f"import {a.name}") for a in node.names if a.name.startswith("hevjax._")]
        elif (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "hevjax"
              and node.attr.startswith("_") and not node.attr.startswith("__")):
            out.append((node.lineno, f"hevjax.{node.attr}"))
    return out


def test_no_experiment_uses_a_private_module():
    offenders = {p.name: _private_uses(p) for p in EXPERIMENTS}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_every_experiment_script_imports(tmp_path):
    """Each script's module level runs (its imports of the public API resolve), in a fresh process."""
    code = ("import importlib.util, sys\n"
            "for path in sys.argv[1:]:\n"
            "    spec = importlib.util.spec_from_file_location('x_' + path.split('/')[-1][:-3], path)\n"
            "    spec.loader.exec_module(importlib.util.module_from_spec(spec))\n"
            "print('ok', len(sys.argv) - 1)\n")
    env = dict(os.environ, HEVJAX_CACHE_DIR=str(tmp_path), MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, "-c", code, *map(str, EXPERIMENTS)], capture_output=True, text=True,
                       env=env, cwd=ROOT / "experiments", timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().endswith(f"ok {len(EXPERIMENTS)}")


def test_every_name_experiments_import_from_hevjax_exists():
    """Imports inside functions too (they run only on their path): each name is public in hevjax."""
    import importlib.util

    import hevjax

    def public(name):
        return hasattr(hevjax, name) or importlib.util.find_spec(f"hevjax.{name}") is not None  # or a submodule

    missing = [(p.name, node.lineno, a.name) for p in EXPERIMENTS for node in ast.walk(ast.parse(p.read_text()))
               if isinstance(node, ast.ImportFrom) and node.module == "hevjax" for a in node.names
               if not public(a.name)]
    attrs = [(p.name, node.lineno, node.attr) for p in EXPERIMENTS for node in ast.walk(ast.parse(p.read_text()))
             if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "hevjax"
             and not hasattr(hevjax, node.attr) and p.name != "bench_previous.py"]
    assert missing == [] and attrs == []


def test_compare_help_lists_the_real_default_strategies(capsys):
    import pytest

    import hevjax
    from hevjax._cli import main

    with pytest.raises(SystemExit):
        main(["compare", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default: {','.join(hevjax.DEFAULT_COMPARE)})" in text


def test_no_function_in_the_package_is_longer_than_80_lines():
    long = []
    for path in sorted((ROOT / "hevjax").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 80:
                long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} "
                            f"({node.end_lineno - node.lineno + 1} lines)")
    assert long == []


def test_architecture_module_table_matches_the_package():
    import re

    text = (ROOT / "docs" / "architecture.md").read_text()
    listed = set()
    for line in text.splitlines():
        if line.startswith("| `"):
            listed |= set(re.findall(r"`([A-Za-z_.]+)`", line.split("|")[1]))
    modules = {p.stem for p in (ROOT / "hevjax").glob("*.py") if p.stem not in ("__init__", "__main__")}
    for sub in (p.parent for p in (ROOT / "hevjax").glob("*/__init__.py")):
        modules |= {sub.name} | {f"{sub.name}.{p.stem}" for p in sub.glob("*.py") if p.stem != "__init__"}
    assert sorted(modules - listed) == [] and sorted(listed - modules) == []


def test_the_commands_write_results_through_one_emitter():
    """Every command's JSON and tables go through ``_cli._emit``: one ``write_json`` call and the
    table printing live there; elsewhere the CLI prints only diagnostics to stderr."""
    src = (ROOT / "hevjax" / "_cli.py").read_text()
    tree = ast.parse(src)
    emit = next(f for f in tree.body if isinstance(f, ast.FunctionDef) and f.name == "_emit")
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    inside = {id(n) for n in ast.walk(emit)}
    writes = [n.lineno for n in calls if n.func.id == "write_json" and id(n) not in inside]
    assert not writes, f"write_json outside _emit at lines {writes}"
    stdout = [n.lineno for n in calls if n.func.id == "print" and id(n) not in inside
              and not any(k.arg == "file" for k in n.keywords)]
    assert not stdout, f"print to standard output outside _emit at lines {stdout}"


def test_the_old_flat_module_paths_still_import():
    code = ("import importlib, warnings; warnings.simplefilter('error')\n"
            "import hevjax\n"
            "from hevjax._moved import MOVED\n"
            "for old, new in MOVED.items():\n"
            "    a, b = importlib.import_module('hevjax.' + old), importlib.import_module('hevjax.' + new)\n"
            "    assert a is b and getattr(hevjax, old) is b and b.__spec__.name == 'hevjax.' + new, old\n"
            "from hevjax._sdp import model_gear, sdp_grid\n"
            "from hevjax._optimal import ECMS, PMP, Replay, dp_solve_cycles, match_psi\n"
            "assert ECMS is hevjax.ECMS and dp_solve_cycles is hevjax.dp_solve_cycles\n"
            "sdp_grid(hevjax.load_vehicle())  # relative imports inside a module imported by its old name\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
