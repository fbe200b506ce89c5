"""Every config under configs/ loads, is locked against typos, and builds its model.

The slow variant (``-m slow``) trains each config for two steps on a few tiny pairs.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
import ml_collections
import pytest

from fmat_jax.losses import LOSS_FIELDS
from fmat_jax.models import build_model, init_params

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted(p.stem for p in (ROOT / "configs").glob("*.py") if p.stem not in ("__init__", "base"))
REQUIRED = ["quickstart", "e2e_kitti", "e2e_tum", "e2e_w8pt", "e2e_no_le", "deepf", "deepf_le", "sift_pointcn", "tiny"]


def _load(name: str) -> ml_collections.ConfigDict:
    import importlib

    return importlib.import_module(f"configs.{name}").get_config()


def test_the_issue_configs_exist():
    assert set(REQUIRED) <= set(CONFIGS), sorted(set(REQUIRED) - set(CONFIGS))


@pytest.mark.parametrize("name", CONFIGS)
def test_config_loads_and_builds(name):
    c = _load(name)
    assert set(c.loss) == set(LOSS_FIELDS)
    model = build_model(c.model)
    shapes = jax.eval_shape(lambda: init_params(model, jax.random.PRNGKey(0), tuple(c.data.image_size),
                                                num_sift=int(c.data.num_sift)))
    assert jax.tree.leaves(shapes)
    if c.model.name == "e2e" and c.model.head == "fc":
        assert c.data.num_query == 0, "the fc head flattens the grid: it cannot train on dense queries"


def test_paper_faithful_configs_have_no_auxiliary_terms():
    for name in ("e2e_kitti", "e2e_tum", "e2e_no_le", "deepf", "deepf_le"):
        loss = _load(name).loss
        assert loss.match_ce == loss.match_l1 == loss.inlier_bce == loss.geometric == 0.0, name
        assert loss.l1 == 0.1 and loss.l2 == 0.01
    # the staged recipe weights l_e 10x the paper's (chosen on val); the odometry row keeps the paper's
    assert _load("e2e_kitti").loss.epipolar == 0.01 and _load("e2e_kitti_odometry_fc").loss.epipolar == 0.001
    assert _load("e2e_no_le").loss.epipolar == 0.0
    assert _load("deepf").loss.epipolar == 0.0 and _load("deepf_le").loss.epipolar == 0.001
    # the staged recipe compares F in [-1, 1] coordinates; the literal end-to-end rows in pixels
    assert _load("e2e_kitti").loss.f_frame == _load("e2e_kitti_odometry_fc").loss.f_frame == "normalized"
    assert _load("e2e_tum").loss.f_frame == _load("deepf").loss.f_frame == "pixels"


def test_command_line_typo_is_an_error(tmp_path):
    res = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / "tiny.py"),
         "--config.train.num_stepz=3", "--workdir", str(tmp_path)],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    assert res.returncode != 0
    assert "num_stepz" in res.stderr


@pytest.mark.slow
@pytest.mark.parametrize("name", CONFIGS)
def test_config_trains_two_steps(name, tmp_path, tiny_cache):
    res = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / f"{name}.py"),
         "--workdir", str(tmp_path / name), f"--config.data.cache_dir={tiny_cache}",
         "--config.data.num_train=4", "--config.data.num_val=4", "--config.data.num_test=4",
         "--config.data.image_scale=0.3", "--config.train.num_steps=2", "--config.train.batch_size=4",
         "--config.train.num_val_pairs=4", "--config.train.progress=False"],
        capture_output=True, text=True, cwd=ROOT, timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "configs" / "refiner").glob("*.py")
                                        if p.stem != "__init__"))
def test_refiner_configs_are_valid(name):
    """``configs/refiner/<set>.py``: a refiner run's config (``train.py`` hands it to ``refiner_lib``)."""
    import importlib

    from fmat_jax import refiner_lib

    c = importlib.import_module(f"configs.refiner.{name}").get_config()
    assert c.model.name == "refiner" and set(c) == set(refiner_lib.default_config())
    refiner_lib.check_config(c)
    refiner_lib.build_refiner(c.model)
    assert c.data.manifest_train.endswith("_train.jsonl") and c.data.manifest_val.endswith("_val.jsonl")
