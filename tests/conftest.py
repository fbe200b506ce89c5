"""Shared fixtures (a tiny rendered synthetic dataset, the tiny config pointing at it, one tiny
trained run) and the one place that marks integration tests.

A test is an ``integration`` test when it starts a subprocess, trains, or runs a whole evaluation
(see :data:`INTEGRATION_CALLS` and :data:`INTEGRATION_FIXTURES`): ``pytest -m "not integration and
not slow"`` is the quick loop over the units, the plain ``pytest`` (CI) runs both (not the slow ones).
"""

from __future__ import annotations

import importlib.util
import inspect
import sys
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
