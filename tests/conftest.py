"""Shared fixtures: a tiny rendered synthetic dataset and the tiny config pointing at it."""

from __future__ import annotations

import importlib.util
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
