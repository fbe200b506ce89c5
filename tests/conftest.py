"""Shared fixtures (a tiny rendered synthetic dataset, the tiny config pointing at it, one tiny
trained run) and the one place that marks integration tests.

A test is an ``integration`` test when it starts a subprocess, trains, or runs a whole evaluation
(see :data:`INTEGRATION_CALLS` and :data:`INTEGRATION_FIXTURES`): ``pytest -m "not integration and
not slow"`` is the quick loop over the units, the plain ``pytest`` (CI) runs both (not the slow ones).

Most of the suite's time is XLA compiling tiny programs: one persistent compilation cache, shared by
the test workers and the subprocesses they start, compiles each once per run, and XLA's CPU backend
optimizations are off (:data:`TEST_XLA_FLAGS`: the tests' programs run on a few small arrays, so LLVM's
passes cost far more than they save; see :func:`pytest_configure`).
"""

from __future__ import annotations

import importlib.util
import inspect
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # configs/ is a top-level folder, not part of the package
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory) -> Path:
    """A data cache directory shared by the tests of one worker (tiny renders are reused)."""
    return tmp_path_factory.mktemp("data_cache")


def make_tiny_config(cache):
    """``configs/tiny.py`` with its data cache in ``cache`` (for module-scoped fixtures too)."""
    from configs import tiny

    c = tiny.get_config()
    c.data.cache_dir = str(cache)
    return c


@pytest.fixture()
def tiny_config(tiny_cache):
    """``configs/tiny.py`` with its data cache in the session's temp dir."""
    return make_tiny_config(tiny_cache)


def load_script(relpath: str, name: str):
    """A repository script (``tools/…``, ``scripts/…``) as a module, for its tests."""
    spec = importlib.util.spec_from_file_location(name, ROOT / relpath)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# XLA flags for the test run (appended to XLA_FLAGS unless the caller set a backend optimization level):
# a tiny train.py run takes 31 s with them against 55 s without (docs/NOTES.md, "Test suite"). They
# change how fast the compiled code runs, not the float semantics (fast-math stays off); jit == eager
# checks compare programs compiled alike.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"

# the cache folder this process made (and removes at the end); None where it was inherited or given
_OWN_CACHE: str | None = None


def pytest_configure(config):
    """One XLA compilation cache for the whole run: the pytest-xdist workers and every subprocess they
    start (``train.py``, a nested ``pytest``) inherit ``JAX_COMPILATION_CACHE_DIR``, a fresh temporary
    folder that the process which made it removes when the run ends.

    Every program is cached (no minimum compile time): a tiny program compiled again costs more than
    reading it back. A cache the caller set (``JAX_COMPILATION_CACHE_DIR`` in the environment) is used
    as it is and kept. Entries are keyed by the program, the JAX version and the devices, so a hit is
    the same executable a compile would give; an unreadable entry is compiled again (JAX warns).
    :data:`TEST_XLA_FLAGS` reach the workers and subprocesses the same way.
    """
    global _OWN_CACHE
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:  # read when the backend starts, after this hook
        os.environ["XLA_FLAGS"] = f"{flags} {TEST_XLA_FLAGS}".strip()
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _OWN_CACHE = tempfile.mkdtemp(prefix="fmat_jax_test_xla_cache_")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if "jax" in sys.modules:  # imported before this hook (a plugin): its config has read the environment
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" in os.environ:  # else JAX's own default stands
            jax.config.update("jax_persistent_cache_min_compile_time_secs",
                              float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_unconfigure(config):
    """Remove the run's cache folder, in the process that made it."""
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


# calls in a test's body, and fixtures it uses, that make it an integration test
INTEGRATION_CALLS = ("subprocess.run(", "subprocess.Popen(", "train_and_evaluate(", "evaluation.evaluate(",
                     "paper.main(")
INTEGRATION_FIXTURES = ("tiny_trained_run", "evaluated")


def pytest_collection_modifyitems(config, items):
    """Mark the integration tests (see the module docstring), from each test's source and fixtures."""
    for item in items:
        fn = getattr(item, "function", None)
        try:
            src = inspect.getsource(fn) if fn is not None else ""
        except (OSError, TypeError):
            src = ""
        if (any(c in src for c in INTEGRATION_CALLS)
                or set(getattr(item, "fixturenames", ())) & set(INTEGRATION_FIXTURES)):
            item.add_marker(pytest.mark.integration)


@pytest.fixture(scope="session")
def tiny_trained_run(tmp_path_factory, tiny_cache):
    """``(workdir, config)`` of one tiny training run (2 steps), shared by every test that needs a
    trained run on disk (one per test worker)."""
    from fmat_jax import train_lib

    c = make_tiny_config(tiny_cache)
    c.train.num_steps = 2
    c.train.eval_every = 2
    c.train.checkpoint_every = 2
    workdir = tmp_path_factory.mktemp("trained_run")
    train_lib.train_and_evaluate(c, workdir)
    return workdir, c
