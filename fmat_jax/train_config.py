"""What a training config must be: checked whole before anything is written, and on resume.

:func:`check_config` refuses a config that cannot train, naming every bad field;
:func:`check_resume_config` refuses to resume a run with a config that differs from the saved
one outside :data:`RESUMABLE_FIELDS`. See ``docs/RELIABILITY.md``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np

from fmat_jax import metrics as M
from fmat_jax.models import build_model, dummy_inputs
from fmat_jax.train_state import EVAL_TERMS, num_query, trainable_modules

__all__ = [
    "RESUMABLE_FIELDS",
    "ADDED_FIELDS",
    "validation_metric_names",
    "best_metric_mode",
    "check_config",
    "check_resume_config",
]

# fields that may differ between a run and its resumption (everything else must match)
RESUMABLE_FIELDS = (
    "train.num_steps", "train.log_every", "train.eval_every", "train.num_val_pairs",
    "train.checkpoint_every", "train.progress", "train.process_id", "data.cache_dir",
    "data.memory_cache_mb", "data.render_workers", "eval",
)

# fields added after runs were made, with the value that means "as before" (resume still works)
ADDED_FIELDS = {"train.init_from": "", "model.fc_parametrization": "paper", "model.fc_init_F": [],
                "train.trainable": [], "model.fc_input": "paper", "model.fc_iterations": 1,
                "model.fc_residual_clip_px": 10.0, "model.fine_window": 0, "model.fine_dim": 16,
                "model.fine_inv_temperature": 20.0, "loss.match_epipolar": 0.0, "loss.match_epipolar_clamp_px": 2.0,
                "train.init_new": [], "loss.f_frame": "pixels", "loss.pass_gamma": 0.0}


def validation_metric_names() -> list[str]:
    """The ``val/...`` names ``train_lib.evaluate_split`` reports (candidates for ``train.best_metric``)."""
    agg = M.aggregate({k: np.ones(1) for k in EVAL_TERMS})
    return sorted(f"val/{k}" for k in agg if k not in ("pairs", "failures"))


def best_metric_mode(metric: str) -> str:
    """``"max"`` for the validation metrics where higher is better (recall, EA coverage), else ``"min"``."""
    return "max" if metric.startswith(("val/recall@", "val/EA_coverage")) else "min"


def _int_field(config: ml_collections.ConfigDict, name: str, minimum: int, errors: list[str]) -> int | None:
    section, field = name.split(".")
    value = config[section].get(field)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        errors.append(f"{name}: expected an integer >= {minimum}, found {value!r}")
        return None
    if value < minimum:
        errors.append(f"{name}: expected an integer >= {minimum}, found {value}")
        return None
    return int(value)


def _float_field(config: ml_collections.ConfigDict, name: str, low: float, high: float, errors: list[str],
                 low_open: bool = False) -> None:
    section, field = name.split(".")
    value = config[section].get(field)
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bound = f"{'(' if low_open else '['}{low:g}, {high:g}]"
        errors.append(f"{name}: expected a finite number in {bound}, found {value!r}")


def check_config(config: ml_collections.ConfigDict, num_devices: int | None = None) -> None:
    """Refuse a config that cannot train, naming every bad field, before anything is written.

    Checks the counts and cadences of ``train`` (``batch_size`` >= 1 and divisible by the
    ``num_devices`` devices, default ``jax.device_count()``; ``num_steps``, ``log_every``,
    ``eval_every``, ``checkpoint_every``, ``keep_checkpoints``, ``num_val_pairs`` >= 1), that
    ``train.best_metric`` is a metric validation reports, the optimizer numbers, and the sizes
    of ``data``; then builds the model and traces its initialization abstractly
    (``jax.eval_shape``, nothing compiled) at ``data.image_size`` with the training inputs
    (E2E: ``data.num_query`` dense queries), which catches an input size the network cannot
    take or a head that does not fit the query count.

    Raises:
      ValueError: listing the bad fields (what was expected, what was found).
    """
    errors, size = _field_errors(config, num_devices)
    if errors:
        raise ValueError("config: " + "; ".join(errors))
    _check_model(config, size)


def _field_errors(config: ml_collections.ConfigDict, num_devices: int | None) -> tuple[list[str], Any]:
    """``(errors, image_size)``: one message per bad field of :func:`check_config`'s numbers
    (image_size None when it is not two integers >= 1)."""
    errors: list[str] = []
    batch = _int_field(config, "train.batch_size", 1, errors)
    n_dev = int(jax.device_count() if num_devices is None else num_devices)
    if batch is not None and batch % n_dev:
        errors.append(f"train.batch_size: expected a multiple of the {n_dev} devices, found {batch}")
    for name in ("train.num_steps", "train.log_every", "train.eval_every", "train.checkpoint_every",
                 "train.keep_checkpoints", "train.num_val_pairs", "data.num_points", "data.num_sift"):
        _int_field(config, name, 1, errors)
    _int_field(config, "data.num_query", 0, errors)
    _int_field(config, "optim.warmup_steps", 0, errors)
    _float_field(config, "optim.learning_rate", 0.0, math.inf, errors)
    _float_field(config, "optim.weight_decay", 0.0, math.inf, errors)
    _float_field(config, "optim.end_lr_fraction", 0.0, 1.0, errors)
    _float_field(config, "optim.clip_norm", 0.0, math.inf, errors, low_open=True)
    metric = config.train.get("best_metric")
    names = validation_metric_names()
    if metric not in names:
        errors.append(f"train.best_metric: expected one of {names}, found {metric!r}")
    size = config.data.get("image_size")
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1 for v in size)):
        errors.append(f"data.image_size: expected (H, W), two integers >= 1, found {size!r}")
        size = None
    return errors, size


def _check_model(config: ml_collections.ConfigDict, size: Any) -> None:
    """Trace the model's initialization abstractly at ``size`` with the training inputs, and
    check that ``train.trainable`` and ``train.init_new`` name modules it has (:func:`check_config`)."""
    try:
        model = build_model(config.model)
        inputs = dummy_inputs(model, tuple(int(v) for v in size), num_sift=int(config.data.num_sift),
                              num_queries=num_query(config) or None)
        shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), inputs)
    except (ValueError, TypeError) as err:
        raise ValueError(
            f"config: model.name={config.model.get('name')!r} cannot train at data.image_size={tuple(size)} "
            f"with data.num_query={num_query(config)}: {err}"
        ) from None
    modules = sorted(shapes["params"])
    for field, names in (("trainable", trainable_modules(config)),
                         ("init_new", tuple(str(v) for v in (config.train.get("init_new") or ())))):
        unknown = [m for m in names if m not in modules]
        if unknown:
            raise ValueError(f"config: train.{field}: {unknown} are not parameter modules of model.name="
                             f"{config.model.get('name')!r}; expected some of {modules} (or ())")


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out


def check_resume_config(saved: Mapping[str, Any], current: Mapping[str, Any], path: Path) -> None:
    """Refuse to resume the run whose config was saved at ``path`` (``saved``) with ``current``
    when they differ in a field outside :data:`RESUMABLE_FIELDS` (``ValueError`` naming them)."""
    a, b = _flatten(saved), _flatten(json.loads(json.dumps(current)))
    for k, default in ADDED_FIELDS.items():  # runs started before a field existed had its default
        if k not in a and b.get(k) == default:
            a[k] = default
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)
                  and not any(k == f or k.startswith(f + ".") for f in RESUMABLE_FIELDS))
    if diff:
        details = "; ".join(f"{k}: saved {a.get(k)!r}, now {b.get(k)!r}" for k in diff[:8])
        raise ValueError(
            f"{path}: this run directory was started with a different config ({details}). "
            f"Use a new --workdir, or resume with the saved config: "
            f"python train.py --config {path} --workdir {path.parent}"
        )
