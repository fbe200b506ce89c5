"""Training, evaluation and loading of the learned full-resolution refiner (:mod:`fmat_jax.models.refiner`).

    python train.py --config configs/refiner/kitti_real.py      # model.name == "refiner"

The data are the GT-verified SIFT matches of a real manifest (``data.gt_matches``: SIFT matches
whose squared symmetric epipolar distance under F_gt is under ``data.gt_threshold`` px²) at the
images' own resolution. Each training example is one pair, ``data.matches_per_pair`` of its matches
(fewer: masked), with every ``pts2`` displaced at random — half by a Gaussian of
``data.displacement_sigma_px``, half uniformly within ``±data.displacement_px`` (what the network's
matches look like at the images' size: mostly sub-pixel, some pixels off) — and images jittered
photometrically (``data.augment_photometric``). The loss is the L1 distance of the refined
``pts2`` from the true one. With ``data.augment_roll_deg > 0`` image 2 of each training example is also
rolled about its centre by an angle uniform in ``±augment_roll_deg`` (``data.examples.roll_image``; its
true matches follow by the same homography, those leaving the image masked), so the refiner sees the
patches of a camera that turned about its optical axis (0: off). Example ``s`` of a run is a pure
function of ``(train.seed, s)``, so a run killed and restarted trains exactly as the uninterrupted
one; validation uses the val manifest's matches with fixed displacements (metrics ``val/median_px``:
median distance of the refined matches from the true ones, ``val/init_median_px`` before refinement,
``val/within_0.5px``).

The batch is sharded over ``jax.devices()`` (``"data"`` axis), parameters replicated, as in
:mod:`fmat_jax.train_lib`; checkpoints, ``metrics.jsonl``, ``config.json`` and the workdir lock are
the same as for every run, so :func:`fmat_jax.checkpoint.restore_for_inference` restores it and
:func:`load_refiner` turns it into a jitted function of one pair.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from fmat_jax.checkpoint import CheckpointStore, restore_for_inference
from fmat_jax.data.examples import photometric_jitter, roll_image
from fmat_jax.data.features import read_gray, to_float_gray
from fmat_jax.data.gt_matches import ensure_gt_matches
from fmat_jax.data.manifest import load_matches, read_manifest
from fmat_jax.data.npgeom import transform_points_np
from fmat_jax.io import atomic_write_text
from fmat_jax.models import refiner as refiner_model
from fmat_jax.train_lib import _append_jsonl, _due, _truncate_jsonl
from fmat_jax.train_state import make_mesh
from fmat_jax.workdir import WorkdirLock

__all__ = ["MIN_MATCHES", "default_config", "check_config", "train_and_evaluate", "RefinerData", "load_refiner",
           "build_refiner"]

log = logging.getLogger(__name__)

#: a pair with fewer verified matches than this is left out of a refiner run's data
MIN_MATCHES = 8


def default_config() -> ml_collections.ConfigDict:
    """Every field of a refiner run (the model's from :func:`fmat_jax.models.refiner.default_config`)."""
    c = ml_collections.ConfigDict()
    c.model = refiner_model.default_config()
    c.data = ml_collections.ConfigDict()
    c.data.manifest_train = ""
    c.data.manifest_val = ""
    c.data.gt_matches_dir = "data_cache/gt_matches"
    c.data.gt_threshold = 0.1
    c.data.gt_num = 512
    c.data.matches_per_pair = 256
    c.data.displacement_px = 3.0
    c.data.displacement_sigma_px = 0.75
    c.data.augment_photometric = 0.5
    # image 2 rolled about its centre by up to this many degrees in training (0: off)
    c.data.augment_roll_deg = 0.0
    c.data.num_val_pairs = 0  # 0: every val pair
    c.train = ml_collections.ConfigDict()
    c.train.batch_size = 8
    c.train.num_steps = 1000
    c.train.seed = 0
    c.train.log_every = 25
    c.train.eval_every = 250
    c.train.checkpoint_every = 250
    c.train.keep_checkpoints = 3
    c.train.progress = True
    c.optim = ml_collections.ConfigDict()
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 50
    c.optim.weight_decay = 1e-4
    c.optim.clip_norm = 1.0
    return c


def check_config(config: ml_collections.ConfigDict) -> None:
    """``ValueError`` naming every bad field of a refiner config."""
    errors = []
    d, t = config.data, config.train
    for name in ("manifest_train", "manifest_val"):
        if not str(d[name]):
            errors.append(f"data.{name}: expected the path of a manifest (.jsonl), got an empty string")
    if not (d.gt_threshold > 0):
        errors.append(f"data.gt_threshold: expected px² > 0, got {d.gt_threshold}")
    for name in ("gt_num", "matches_per_pair"):
        if int(d[name]) < 8:
            errors.append(f"data.{name}: expected an integer >= 8, got {d[name]}")
    search = int(config.model.search)
    if not (0 <= d.displacement_px < search):
        errors.append(f"data.displacement_px: expected pixels in [0, model.search = {search}), got "
                      f"{d.displacement_px} (a target outside the window cannot be reached)")
    if not (d.displacement_sigma_px >= 0):
        errors.append(f"data.displacement_sigma_px: expected pixels >= 0, got {d.displacement_sigma_px}")
    if not (0.0 <= d.augment_photometric <= 1.0):
        errors.append(f"data.augment_photometric: expected a strength in [0, 1], got {d.augment_photometric}")
    if not (0.0 <= d.get("augment_roll_deg", 0.0) <= 180.0):
        errors.append(f"data.augment_roll_deg: expected degrees in [0, 180], got {d.augment_roll_deg}")
    n = jax.device_count()
    if int(t.batch_size) < 1 or int(t.batch_size) % n:
        errors.append(f"train.batch_size: expected a positive multiple of the {n} devices, got {t.batch_size}")
    for name in ("num_steps", "log_every", "eval_every", "checkpoint_every", "keep_checkpoints"):
        if int(t[name]) < 1:
            errors.append(f"train.{name}: expected an integer >= 1, got {t[name]}")
    if not (config.optim.learning_rate > 0):
        errors.append(f"optim.learning_rate: expected > 0, got {config.optim.learning_rate}")
    if errors:
        raise ValueError("refiner config: " + "; ".join(errors))


def build_refiner(model_cfg: Mapping[str, Any]) -> refiner_model.Refiner:
    """The :class:`~fmat_jax.models.refiner.Refiner` of ``model_cfg`` (unknown fields: ``ValueError``)."""
    defaults = refiner_model.default_config()
    unknown = sorted(set(model_cfg.keys()) - set(defaults.keys()))
    if unknown:
        raise ValueError(f"model config for 'refiner': unknown fields {unknown}; expected a subset of "
                         f"{sorted(defaults.keys())}")
    kw = {k: model_cfg[k] if k in model_cfg else defaults[k] for k in defaults.keys() if k != "name"}
    kw = {k: tuple(int(x) for x in v) if isinstance(v, list | tuple) else v for k, v in kw.items()}
    return refiner_model.Refiner(**kw)


class RefinerData:
    """The pairs of one manifest with their GT-verified SIFT matches, images held in memory (uint8).

    Pairs with fewer than :data:`MIN_MATCHES` verified matches are left out (a warning names them).

    Raises:
      ValueError: the manifest's images differ in size (a batch stacks them), naming the image, or
        no pair is left.
    """

    def __init__(self, manifest: str | os.PathLike, data_cfg: ml_collections.ConfigDict, *, progress: bool = True):
        records = read_manifest(manifest)
        records = ensure_gt_matches(records, data_cfg.gt_matches_dir, threshold=float(data_cfg.gt_threshold),
                                    num=int(data_cfg.gt_num), progress=progress, workers=2)
        self.images1, self.images2, self.pts1, self.pts2 = [], [], [], []
        shape = None
        skipped = []
        for rec in records:
            m = load_matches(rec)
            if m["points1"].shape[0] < MIN_MATCHES:
                skipped.append(f"{rec.image1.name} | {rec.image2.name} ({m['points1'].shape[0]})")
                continue
            # uint8 kept as read (a quarter of the memory), any other depth as float32 in [0, 1]
            a, b = (img if img.dtype == np.uint8 else to_float_gray(img)
                    for img in (read_gray(rec.image1), read_gray(rec.image2)))
            for img, path in ((a, rec.image1), (b, rec.image2)):
                shape = shape or img.shape
                if img.shape != shape:
                    raise ValueError(f"{manifest}: {path} is {img.shape[1]}x{img.shape[0]}, the first image "
                                     f"{shape[1]}x{shape[0]}: a refiner run needs one image size per manifest")
            self.images1.append(a)
            self.images2.append(b)
            self.pts1.append(np.asarray(m["points1"], np.float32))
            self.pts2.append(np.asarray(m["points2"], np.float32))
        if skipped:
            log.warning("%s: %d of %d pairs have fewer than %d SIFT matches within %g px² of their F "
                        "(data.gt_threshold) and are left out: %s", manifest, len(skipped), len(records), MIN_MATCHES,
                        data_cfg.gt_threshold, ", ".join(skipped[:10]) + (" ..." if len(skipped) > 10 else ""))
        if not self.pts1:
            raise ValueError(f"{manifest}: no pair has {MIN_MATCHES} or more SIFT matches within "
                             f"{data_cfg.gt_threshold} px² of its F (data.gt_threshold): nothing to train or "
                             f"validate on")
        self.shape = shape

    def __len__(self) -> int:
        return len(self.pts1)

    def example(self, i: int, rng: np.random.Generator, data_cfg: ml_collections.ConfigDict,
                augment: bool) -> dict[str, np.ndarray]:
        """Pair ``i`` with ``matches_per_pair`` matches drawn from ``rng``, ``pts2`` displaced."""
        k = int(data_cfg.matches_per_pair)
        n = self.pts1[i].shape[0]
        idx = rng.choice(n, size=min(n, k), replace=False)
        mask = np.zeros(k, np.float32)
        mask[:idx.size] = 1.0
        idx = np.concatenate([idx, np.zeros(k - idx.size, idx.dtype)])
        p1, p2 = self.pts1[i][idx], self.pts2[i][idx]
        gauss = rng.normal(0.0, float(data_cfg.displacement_sigma_px), (k, 2))
        d = float(data_cfg.displacement_px)
        unif = rng.uniform(-d, d, (k, 2))
        delta = np.where(rng.uniform(size=(k, 1)) < 0.5, gauss, unif)
        delta = np.clip(delta, -d, d).astype(np.float32)
        im1, im2 = to_float_gray(self.images1[i]), to_float_gray(self.images2[i])
        roll = float(data_cfg.get("augment_roll_deg", 0.0))
        if augment and roll > 0:
            im2, H = roll_image(im2, float(rng.uniform(-roll, roll)))
            p2 = transform_points_np(H, p2).astype(np.float32)  # H = K Rz K⁻¹ is affine
            h, w = im2.shape
            mask = mask * ((p2[:, 0] >= 0) & (p2[:, 0] <= w - 1) & (p2[:, 1] >= 0) & (p2[:, 1] <= h - 1))
        s = float(data_cfg.augment_photometric)
        if augment and s > 0:
            im1, im2 = photometric_jitter(im1, rng, s), photometric_jitter(im2, rng, s)
        return {"image1": im1, "image2": im2, "pts1": p1, "init2": p2 + delta, "target2": p2, "mask": mask}

    def batch(self, indices: np.ndarray, rngs: list[np.random.Generator], data_cfg, augment: bool):
        exs = [self.example(int(i), r, data_cfg, augment) for i, r in zip(indices, rngs)]
        return {k: np.stack([e[k] for e in exs]) for k in exs[0]}


def _loss_fn(model, params, batch):
    refined, _ = jax.vmap(lambda a, b, p, q: model.apply({"params": params}, a, b, p, q))(
        batch["image1"], batch["image2"], batch["pts1"], batch["init2"])
    err = jnp.abs(refined - batch["target2"]).sum(-1)
    mask = batch["mask"]
    loss = jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)
    return loss, refined


def _errors(refined: np.ndarray, batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean errors (px) of the valid matches after and before refinement."""
    m = batch["mask"] > 0
    after = np.linalg.norm(refined - batch["target2"], axis=-1)[m]
    before = np.linalg.norm(batch["init2"] - batch["target2"], axis=-1)[m]
    return after, before


def evaluate(model, params, data: RefinerData, config, apply_fn: Callable | None = None) -> dict[str, float]:
    """``val/median_px``, ``val/mean_px``, ``val/within_0.5px`` (refined) and ``val/init_median_px``
    over the pairs of ``data`` with fixed displacements (seeded by ``train.seed`` and the pair index)."""
    n = len(data) if int(config.data.num_val_pairs) <= 0 else min(len(data), int(config.data.num_val_pairs))
    bs = int(config.train.batch_size)
    fn = apply_fn or jax.jit(lambda p, b: _loss_fn(model, p, b)[1])
    after, before = [], []
    for start in range(0, n, bs):
        idx = np.arange(start, min(n, start + bs))
        idx = np.concatenate([idx, np.full(bs - idx.size, idx[-1])])  # pad the last batch
        rngs = [np.random.default_rng([int(config.train.seed), 10**6 + int(i)]) for i in idx]
        batch = data.batch(idx, rngs, config.data, augment=False)
        refined = np.asarray(jax.device_get(fn(params, batch)))
        keep = slice(0, min(n, start + bs) - start)
        a, b = _errors(refined[keep], {k: v[keep] for k, v in batch.items()})
        after.append(a)
        before.append(b)
    a, b = np.concatenate(after), np.concatenate(before)
    return {"val/median_px": float(np.median(a)), "val/mean_px": float(np.mean(a)),
            "val/within_0.5px": float(np.mean(a < 0.5)), "val/init_median_px": float(np.median(b))}


def _schedule(optim, num_steps: int):
    warm = max(1, min(int(optim.warmup_steps), num_steps))
    return optax.warmup_cosine_decay_schedule(0.0, float(optim.learning_rate), warm, max(num_steps, warm + 1))


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict[str, Any]:
    """Train the refiner of ``config`` in ``workdir``, resuming from its last intact checkpoint.

    Writes ``config.json``, ``metrics.jsonl`` (the loss every ``log_every`` steps, the val metrics
    every ``eval_every``), ``checkpoints/`` (the last ``keep_checkpoints`` and the best by
    ``val/median_px``) and ``train_summary.json``. A config that differs from the saved one in the
    model or data is an error (resuming would mix two runs); a first start that fails before
    training (bad data) leaves no folder behind.
    """
    check_config(config)
    workdir = Path(workdir)
    created = not workdir.exists()
    workdir.mkdir(parents=True, exist_ok=True)
    lock = WorkdirLock(workdir)
    lock.acquire()
    store = None
    started = False
    try:
        cfg_path = workdir / "config.json"
        if cfg_path.exists():
            saved = json.loads(cfg_path.read_text())
            now = json.loads(config.to_json())
            for key in ("model", "data"):
                if saved.get(key) != now.get(key):
                    raise ValueError(f"{cfg_path}: config.{key} differs from the saved run's; use another --workdir")
        train_data = RefinerData(config.data.manifest_train, config.data, progress=bool(config.train.progress))
        val_data = RefinerData(config.data.manifest_val, config.data, progress=bool(config.train.progress))
        atomic_write_text(cfg_path, config.to_json(indent=2))
        started = True
        store = CheckpointStore(workdir / "checkpoints", max_to_keep=int(config.train.keep_checkpoints),
                                best_metric="val/median_px", best_mode="min")
        return _train(config, workdir, store, train_data, val_data)
    finally:
        if store is not None:
            store.close()
        lock.release()
        if created and not started:
            with contextlib.suppress(OSError):
                workdir.rmdir()  # only if empty: a failed first start leaves no folder behind


def _train(config, workdir: Path, store: CheckpointStore, train_data: RefinerData,
           val_data: RefinerData) -> dict[str, Any]:
    from tqdm import tqdm

    model = build_refiner(config.model)
    num_steps = int(config.train.num_steps)
    tx = optax.chain(optax.clip_by_global_norm(float(config.optim.clip_norm)),
                     optax.adamw(_schedule(config.optim, num_steps), weight_decay=float(config.optim.weight_decay)))
    mesh = make_mesh()
    repl, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    h, w = train_data.shape
    k = int(config.data.matches_per_pair)
    dummy = (jnp.zeros((h, w)), jnp.zeros((h, w)), jnp.zeros((k, 2)), jnp.zeros((k, 2)))
    params = jax.jit(model.init)(jax.random.PRNGKey(int(config.train.seed)), *dummy)["params"]
    state = {"params": params, "opt_state": tx.init(params), "step": jnp.int32(0)}
    start = 0
    if store.latest_step() is not None:
        start, state = store.restore_latest_intact(state)
        log.info("resuming %s at step %d", workdir, start)
    state = jax.device_put(state, repl)
    metrics_path = workdir / "metrics.jsonl"
    _truncate_jsonl(metrics_path, start)

    @functools.partial(jax.jit, donate_argnums=0)
    def train_step(state, batch):
        (loss, _), grads = jax.value_and_grad(lambda p: _loss_fn(model, p, batch), has_aux=True)(state["params"])
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        finite = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(params)]))
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, loss, finite

    apply_fn = jax.jit(lambda p, b: _loss_fn(model, p, b)[1])
    bs, seed = int(config.train.batch_size), int(config.train.seed)
    vals: dict[str, float] = {}
    t0, done = time.time(), 0
    bar = tqdm(total=num_steps, initial=start, unit="step", dynamic_ncols=True, desc="train refiner",
               disable=not config.train.progress)
    for step in range(start + 1, num_steps + 1):
        rng = np.random.default_rng([seed, step])
        idx = rng.integers(0, len(train_data), bs)
        rngs = [np.random.default_rng([seed, step, j]) for j in range(bs)]
        batch = jax.device_put(train_data.batch(idx, rngs, config.data, augment=True), shard)
        state, loss, finite = train_step(state, batch)
        loss = float(loss)
        if not (math.isfinite(loss) and bool(finite)):
            raise FloatingPointError(f"non-finite loss or parameters at step {step} (loss {loss}); the last good "
                                     f"checkpoint (step {store.latest_step()}) is kept in {workdir / 'checkpoints'}")
        done += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}")
        if _due(step, config.train.log_every, num_steps):
            _append_jsonl(metrics_path, {"step": step, "train/loss": loss,
                                        "steps_per_s": done / max(time.time() - t0, 1e-9)})
        eval_now = _due(step, config.train.eval_every, num_steps)
        if eval_now:
            vals = evaluate(model, state["params"], val_data, config, apply_fn)
            _append_jsonl(metrics_path, {"step": step, **vals})
            bar.write(f"step {step}: " + ", ".join(f"{k}={v:.4g}" for k, v in vals.items()))
        if _due(step, config.train.checkpoint_every, num_steps):
            store.save(step, jax.device_get(state), metrics=vals if eval_now else None,
                       metadata={"config": config.to_dict(), "kind": "refiner"})
    bar.close()
    store.wait()
    if not vals:  # a finished run started again: report its last checkpoint
        vals = evaluate(model, state["params"], val_data, config, apply_fn)
    summary = {"step": num_steps, **vals, "steps_per_s": done / max(time.time() - t0, 1e-9) if done else None}
    atomic_write_text(workdir / "train_summary.json", json.dumps(summary, indent=2))
    return summary


def load_refiner(path: str | os.PathLike) -> tuple[refiner_model.Refiner, Any, Callable]:
    """A trained refiner: a shipped model's name (``fmat_jax.pretrained``) or a run / checkpoint folder.

    Returns:
      ``(model, params, refine)`` with ``refine(image1, image2, pts1, pts2) -> (pts2_refined,
      score)`` jitted, for one pair (images ``(H, W)`` float32 in [0, 1], points ``(N, 2)``).
    Raises:
      ValueError: the checkpoint is not a refiner's (its config's ``model.name``).
    """
    from fmat_jax import pretrained

    src = pretrained.path(str(path)) if isinstance(path, str) and pretrained.is_name(path) else path
    params, meta = restore_for_inference(src)
    model_cfg = (meta.get("config") or {}).get("model") or {}
    if model_cfg.get("name") != "refiner":
        raise ValueError(f"{path}: not a refiner checkpoint (its config's model.name is {model_cfg.get('name')!r}, "
                         f"expected 'refiner'; train one with train.py --config configs/refiner/kitti_real.py)")
    model = build_refiner(model_cfg)
    refine = jax.jit(lambda p, a, b, q1, q2: model.apply({"params": p}, a, b, q1, q2))
    return model, params, functools.partial(refine, params)
