import jax

jax.config.update("jax_enable_x64", True)

import hypothesis  # noqa: E402
import pytest  # noqa: E402

import hevjax  # noqa: E402

hypothesis.settings.register_profile("default", deadline=None, max_examples=60, derandomize=True)
hypothesis.settings.register_profile("thorough", deadline=None, max_examples=1000)
hypothesis.settings.load_profile("default")


@pytest.fixture(scope="session")
def params():
    return hevjax.load_vehicle()


@pytest.fixture(scope="session")
def all_cycles():
    return [hevjax.load_cycle(name) for name in hevjax.shipped_cycles()]


@pytest.fixture(autouse=True, scope="session")
def _private_cache_dir(tmp_path_factory):
    """SDP maps solved by tests go to a temporary cache, never the user's. The CLI's compilation
    cache is off (``HEVJAX_COMPILATION_CACHE=0``): tests compile as a library user does, and a test
    that patches a function sees it traced (tests/test_cache.py and tests/test_programs.py test
    the switch, the cache and the kept programs)."""
    import os

    saved = {k: os.environ.get(k) for k in ("HEVJAX_CACHE_DIR", "HEVJAX_COMPILATION_CACHE")}
    os.environ["HEVJAX_CACHE_DIR"] = str(tmp_path_factory.mktemp("hevjax-cache"))
    os.environ["HEVJAX_COMPILATION_CACHE"] = "0"
    yield
    for k, old in saved.items():
        if old is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = old


def restore_session_compilation_cache():
    """The test session's state after a test that switched the compilation cache on: off."""
    hevjax.disable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module. XLA's CPU executables hold memory
    mappings; kept for the whole run, the suite's few thousand programs approach the kernel's
    per-process limit (vm.max_map_count, 65 530), where compilation aborts."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()
