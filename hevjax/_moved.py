"""Old private module paths, kept importable: before the packages by concern (``model``,
``cycles``, ``strategies``, ``solvers``, ``study``) the modules were flat, and code may still
``import hevjax._sdp``. A finder on ``sys.meta_path`` answers each old name with the module
itself (``hevjax._sdp is hevjax.strategies._sdp``), imported on first use; ``hevjax._optimal``
is a module of its own (its contents were split)."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

MOVED = {  # old name under hevjax -> where it lives now
    "_config": "model._config",
    "_data": "model._data",
    "_maps": "model._maps",
    "_params": "model._params",
    "_interp": "model._interp",
    "_powertrain": "model._powertrain",
    "_metrics": "model._metrics",
    "_validation": "model._validation",
    "_cycles": "cycles._cycles",
    "_generate": "cycles._generate",
    "_markov": "cycles._markov",
    "_control": "strategies._control",
    "_driveability": "strategies._driveability",
    "_sdp": "strategies._sdp",
    "_sdp_mlp": "strategies._sdp_mlp",
    "_calibrate": "strategies._calibrate",
    "_dp": "solvers._dp",
    "_policy_iteration": "solvers._policy_iteration",
    "_study": "study._runs",
}


_OWN_SPECS: dict = {}  # old name -> the module's own spec, between create_module and exec_module


class _OldPath(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        if fullname.startswith("hevjax.") and fullname[len("hevjax."):] in MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        module = importlib.import_module("hevjax." + MOVED[spec.name[len("hevjax."):]])
        _OWN_SPECS[spec.name] = module.__spec__  # the import system replaces it with the old name's next
        return module

    def exec_module(self, module):
        # already imported under its own name: give it back its own __spec__ (relative imports read it)
        module.__spec__ = _OWN_SPECS.pop(module.__spec__.name)


def install() -> None:
    """Add the finder to ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _OldPath) for f in sys.meta_path):
        sys.meta_path.append(_OldPath())


SHIMS = ("_optimal", "_reproduce")  # old modules kept as files of re-exports


def old_module(name: str):
    """The module an old attribute name of ``hevjax`` stands for (``hevjax._sdp``), or ``None``."""
    return importlib.import_module(f"hevjax.{name}") if name in MOVED or name in SHIMS else None
