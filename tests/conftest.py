import os

# The suite's programs run for milliseconds and compile for seconds: XLA compiles them with LLVM's
# optimisation off and its older fusion emitter, about half the compile time. -fast-isel=false keeps
# the default build's fused multiply-adds (without it, results move by ULPs and three tests fail:
# docs/performance.md, "Test suite"). HEVJAX_TEST_XLA_OPTIMISE=1 compiles as a user's process does.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
                  "--xla_cpu_use_fusion_emitters=false --xla_backend_extra_options=-fast-isel=false")
if os.environ.get("HEVJAX_TEST_XLA_OPTIMISE", "0").strip().lower() in ("", "0", "false", "no", "off"):
    if TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import collections  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402

import hypothesis  # noqa: E402
import pytest  # noqa: E402

import hevjax  # noqa: E402

hypothesis.settings.register_profile("default", deadline=None, max_examples=60, derandomize=True)
hypothesis.settings.register_profile("thorough", deadline=None, max_examples=1000)
hypothesis.settings.load_profile("default")

# The standard statics of the suite: a test that needs a candidate grid or a SOC grid but not a
# particular size takes these, so that its programs are those of the other files.
N_TORQUES = 5
N_SOC = 21
SHORT_PAIR = "nedc,udds"  # the standard 2-cycle set
SHORT_TRIO = "nedc,udds,wltc_class3b"  # the standard 3-cycle set

# --- the compile budget -------------------------------------------------------------------------
# One persistent compilation cache for the whole run, shared by the xdist workers and by the CLI
# runs and subprocesses the tests start (each worker's cache folder links its ``xla/`` to it).
# Compiled programs stay in memory until the process's memory mappings near the kernel's limit.
RUN_CACHE_ENV = "HEVJAX_TEST_RUN_CACHE"
MAPPINGS_RELEASE_AT = 40_000  # of vm.max_map_count (65 530 by default): release the compiled programs
_compiles = collections.Counter()  # this process: "traces", "backend" (compilations, from the cache or not), "hits"
_compiles_lock = threading.Lock()
_figures: dict = {}  # name -> text: figures that tests report in the run's closing lines
_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "traces", "/jax/core/compile/backend_compile_duration": "backend",
           "/jax/compilation_cache/cache_hits": "hits"}


# jax's own lifting of a Python value to an array (jnp.array(0)): compiled at every call in jax 0.10,
# not a program of hevjax; counted apart
_EAGER = ("stage", "jit(stage)")


def _on_event(event, *_, fun_name=None, **__):
    what = _EVENTS.get(event)
    if what is not None:
        with _compiles_lock:
            _compiles[f"eager {what}" if fun_name in _EAGER else what] += 1


def compile_counts() -> dict:
    """This process so far: ``traces`` (jaxpr traces), ``backend`` (programs lowered to XLA: compiled,
    or loaded from the compilation cache) and ``hits`` (of those, loaded from the cache), jax's
    eager lifts of Python values (:data:`_EAGER`) not counted."""
    with _compiles_lock:
        return {k: _compiles[k] for k in ("traces", "backend", "hits")}


def record_figure(name: str, text: str) -> None:
    """A figure printed with the run's closing lines (not summed over the workers: the last one wins)."""
    _figures[name] = text


def _is_worker(config) -> bool:
    return hasattr(config, "workerinput")


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_listener(_on_event)
    jax.monitoring.register_event_duration_secs_listener(_on_event)
    if not _is_worker(config) and not os.environ.get(RUN_CACHE_ENV):
        config._hevjax_session_cache = tempfile.mkdtemp(prefix="hevjax-test-xla-")
        os.environ[RUN_CACHE_ENV] = config._hevjax_session_cache  # the workers inherit it


def pytest_unconfigure(config):
    folder = getattr(config, "_hevjax_session_cache", None)
    if folder:
        os.environ.pop(RUN_CACHE_ENV, None)
        shutil.rmtree(folder, ignore_errors=True)


def session_compilation_cache() -> str:
    return os.environ[RUN_CACHE_ENV]


@pytest.fixture(autouse=True, scope="session")
def _private_cache_dir(tmp_path_factory):
    """SDP maps solved by tests go to a temporary cache folder, never the user's; its ``xla/`` is the
    run's shared compilation cache, which the in-process CLI runs and the subprocesses use too.
    tests/test_cache.py tests the cache-off path."""
    saved = {k: os.environ.get(k) for k in ("HEVJAX_CACHE_DIR", "HEVJAX_COMPILATION_CACHE")}
    os.environ["HEVJAX_CACHE_DIR"] = cache_folder_sharing_programs(tmp_path_factory.mktemp("hevjax-cache"))
    os.environ["HEVJAX_COMPILATION_CACHE"] = "1"
    hevjax.enable_compilation_cache(session_compilation_cache())
    yield
    for k, old in saved.items():
        if old is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = old


def cache_folder_sharing_programs(folder) -> str:
    """``folder`` made a private hevjax cache folder (artefacts of its own) whose compiled programs
    are the run's (``xla/`` links to the session's compilation cache): for subprocesses."""
    os.makedirs(folder, exist_ok=True)
    link = os.path.join(folder, "xla")
    if not os.path.lexists(link):
        os.symlink(session_compilation_cache(), link, target_is_directory=True)
    return str(folder)


def restore_session_compilation_cache():
    """The test session's compilation cache again, after a test that moved or switched it off."""
    hevjax.enable_compilation_cache(session_compilation_cache())


def _mappings() -> int:
    try:
        with open("/proc/self/maps", "rb") as fh:
            return fh.read().count(b"\n")
    except OSError:  # not Linux: count tests instead
        _compiles["tests"] += 1
        return MAPPINGS_RELEASE_AT if _compiles["tests"] % 50 == 0 else 0


@pytest.fixture(autouse=True)
def _compile_budget():
    """After each test: the session's compilation cache is back if the test moved it (the CLI
    points it at ``$HEVJAX_CACHE_DIR``), and compiled programs are released only when this
    process's memory mappings near the kernel's per-process limit (XLA's CPU executables hold
    mappings; at vm.max_map_count compilation aborts)."""
    yield
    from hevjax import _programs

    if jax.config.jax_compilation_cache_dir != session_compilation_cache():
        restore_session_compilation_cache()
    if _mappings() >= MAPPINGS_RELEASE_AT:
        import gc

        jax.clear_caches()
        _programs.clear_memory()
        gc.collect()
        _compiles["released"] += 1


@pytest.fixture(scope="session")
def params():
    return hevjax.load_vehicle()


@pytest.fixture(scope="session")
def all_cycles():
    return [hevjax.load_cycle(name) for name in hevjax.shipped_cycles()]


@pytest.fixture(scope="session")
def short_pair():
    """The standard 2-cycle set (NEDC, UDDS)."""
    return hevjax.load_cycles(SHORT_PAIR)


@pytest.fixture(scope="session")
def short_trio():
    """The standard 3-cycle set (NEDC, UDDS, WLTC class 3b)."""
    return hevjax.load_cycles(SHORT_TRIO)


# --- the count of compiled programs, summed over the workers --------------------------------------
def pytest_sessionfinish(session):
    if _is_worker(session.config):
        session.config.workeroutput["hevjax_compiles"] = dict(_compiles)
        session.config.workeroutput["hevjax_figures"] = dict(_figures)


def pytest_testnodedown(node, error):
    out = getattr(node, "workeroutput", {})
    total = node.config.__dict__.setdefault("_hevjax_compiles", collections.Counter())
    total.update(out.get("hevjax_compiles", {}))
    node.config.__dict__.setdefault("_hevjax_figures", {}).update(out.get("hevjax_figures", {}))


def pytest_terminal_summary(terminalreporter, config):
    if _is_worker(config):
        return
    total = getattr(config, "_hevjax_compiles", None) or _compiles
    figures = getattr(config, "_hevjax_figures", None) or _figures
    hits = total.get("hits", 0)
    if not total.get("backend"):
        return  # nothing compiled (a collection, or a run of pure-Python tests)
    terminalreporter.write_line(
        f"hevjax: {total.get('backend', 0) - hits} programs compiled by XLA, {hits} loaded from the run's "
        f"compilation cache, {total.get('traces', 0)} traces; compiled programs released {total.get('released', 0)} "
        f"times")
    for name, text in sorted(figures.items()):
        terminalreporter.write_line(f"hevjax: {name}: {text}")
