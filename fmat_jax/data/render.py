"""Render synthetic pairs (:mod:`fmat_jax.data.synthetic`) to disk as a plain-manifest set.

Layout of ``out_dir`` (``docs/ARCHITECTURE.md``, "The plain manifest")::

    images/000000_1.png, images/000000_2.png   8-bit grayscale PNGs
    matches/000000.npz                         float32 points1, points2 (N, 2), depth1 (N,),
                                               query1, query2 (Q, 2), query_visible (Q,) (0/1);
                                               plus the pair's float64 F, K1, K2, R, t and the
                                               parameters that made it (to validate a re-run)
    pairs.jsonl                                one line per pair: image1, image2, F, K1, K2, R, t,
                                               matches, and extras preset, seed, index, drive,
                                               texture_split, image_scale, width, height
    .complete                                  JSON of the parameters, written last

Every file is written atomically (temporary name, then ``os.replace``); a pair's ``.npz`` is
written after its two images, so a pair whose ``.npz`` is there and names the same parameters is
complete. ``pairs.jsonl`` and ``.complete`` are written only when every pair is there, so an
interrupted run leaves no manifest, and re-running skips the pairs already on disk.
:func:`is_complete` tells a caller whether a folder can be reused as it is.

CLI::

    python -m fmat_jax.data.render --preset kitti_odometry --num 200 --seed 0 --out /tmp/kodo \\
        [--split train|val|test] [--scale 1.0] [--workers 1]
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import struct
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fmat_jax.data import synthetic
from fmat_jax.data.manifest import PairRecord, write_manifest
from fmat_jax.data.synthetic.cameras import check_ids, scaled_size
from fmat_jax.io import atomic_write_bytes, atomic_write_json

__all__ = [
    "RENDER_FORMAT_VERSION",
    "SPLITS",
    "render_set",
    "render_splits",
    "is_complete",
    "split_seed",
    "main",
]

#: bump when the renderer's output changes, so that old caches are not reused
RENDER_FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
_SPLIT_CODE = {"train": 0, "val": 1, "test": 2}
_MARKER = ".complete"
_MANIFEST = "pairs.jsonl"
_PARAM_KEYS = ("preset", "num", "seed", "texture_split", "image_scale", "max_points", "num_queries", "version")


def split_seed(seed: int, split: str) -> int:
    """The set seed of one split of :func:`render_splits`: ``10 * seed + {train: 0, val: 1,
    test: 2}`` (distinct for every (seed, split))."""
    if split not in _SPLIT_CODE:
        raise ValueError(f"split: expected one of {list(SPLITS)}, got {split!r}")
    return 10 * int(seed) + _SPLIT_CODE[split]


def _paths(out_dir: Path, index: int) -> tuple[Path, Path, Path]:
    stem = f"{index:06d}"
    return (out_dir / "images" / f"{stem}_1.png", out_dir / "images" / f"{stem}_2.png",
            out_dir / "matches" / f"{stem}.npz")


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, or None if the file is not a PNG."""
    try:
        with path.open("rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def _identity(preset: str, seed: int, index: int, texture_split: str, image_scale: float,
              max_points: int, num_queries: int) -> dict[str, Any]:
    return {
        "preset": preset,
        "seed": int(seed),
        "index": int(index),
        "texture_split": texture_split,
        "image_scale": float(image_scale),
        "max_points": int(max_points),
        "num_queries": int(num_queries),
        "version": RENDER_FORMAT_VERSION,
    }


def _existing_pair(out_dir: Path, ident: dict[str, Any]) -> dict[str, Any] | None:
    """The stored metadata of a pair if its three files exist and were made with ``ident``."""
    p1, p2, pm = _paths(out_dir, ident["index"])
    if not (p1.is_file() and p2.is_file() and pm.is_file()):
        return None
    try:
        with np.load(pm, allow_pickle=False) as z:
            meta = {k: np.array(z[k]) for k in z.files}
    except (ValueError, OSError, EOFError):
        return None
    for k, v in ident.items():
        if k not in meta:
            return None
        stored = meta[k].item()
        if stored != v:
            return None
    size = (int(meta["width"]), int(meta["height"]))
    if _png_size(p1) != size or _png_size(p2) != size:
        return None
    return meta


def _encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("cv2.imencode failed to encode a PNG")
    return buf.tobytes()


def _render_and_write(job: tuple[str, Path, dict[str, Any]]) -> dict[str, Any]:
    """Renders one pair and writes its files (images first, the .npz last). Returns metadata."""
    preset, out_dir, ident = job
    pair = synthetic.render_pair(
        preset,
        ident["seed"],
        ident["index"],
        ident["texture_split"],
        image_scale=ident["image_scale"],
        max_points=ident["max_points"],
        num_queries=ident["num_queries"],
    )
    p1, p2, pm = _paths(out_dir, ident["index"])
    atomic_write_bytes(p1, _encode_png(pair["image1"]))
    atomic_write_bytes(p2, _encode_png(pair["image2"]))
    arrays: dict[str, np.ndarray] = {
        "points1": pair["points1"].astype(np.float32),
        "points2": pair["points2"].astype(np.float32),
        "depth1": pair["depth1"].astype(np.float32),
        "query1": pair["query1"].astype(np.float32),
        "query2": pair["query2"].astype(np.float32),
        "query_visible": pair["query_visible"].astype(np.float32),
        "F": pair["F"],
        "K1": pair["K1"],
        "K2": pair["K2"],
        "R": pair["R"],
        "t": pair["t"],
        "drive": np.int64(pair["drive"]),
        "width": np.int64(pair["size"][0]),
        "height": np.int64(pair["size"][1]),
    }
    for k, v in ident.items():
        arrays[k] = np.asarray(v)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(pm, buf.getvalue())
    return {k: arrays[k] for k in ("F", "K1", "K2", "R", "t", "drive", "width", "height")}


def _worker_init() -> None:
    cv2.setNumThreads(1)


def _read_marker(out_dir: Path) -> dict[str, Any] | None:
    try:
        obj = json.loads((out_dir / _MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def is_complete(out_dir: str | os.PathLike[str], **params: Any) -> bool:
    """Whether ``out_dir`` holds a finished set made with ``params``.

    Args:
      out_dir: the folder of :func:`render_set`.
      **params: any of ``preset``, ``num``, ``seed``, ``texture_split``, ``image_scale``,
        ``max_points``, ``num_queries``; each given one must equal the finished set's value.
        The format version must always match the current renderer's.

    Returns:
      True when the ``.complete`` marker and ``pairs.jsonl`` exist and the parameters match.
    """
    unknown = sorted(set(params) - set(_PARAM_KEYS))
    if unknown:
        raise ValueError(f"is_complete: unknown parameter(s) {unknown}; expected some of {list(_PARAM_KEYS)}")
    out_dir = Path(out_dir)
    marker = _read_marker(out_dir)
    if marker is None or not (out_dir / _MANIFEST).is_file():
        return False
    if marker.get("version") != RENDER_FORMAT_VERSION:
        return False
    for k, v in params.items():
        if k not in marker:
            return False
        if k == "image_scale":
            if not math.isclose(float(marker[k]), float(v), rel_tol=0, abs_tol=1e-12):
                return False
        elif k == "preset":
            if marker[k] != synthetic.get_preset(v).name:
                return False
        elif marker[k] != v:
            return False
    return True


def _render_missing(name: str, out_dir: Path, todo: list[dict[str, Any]], metas: dict[int, dict[str, Any]], *,
                    desc: str, progress: bool, workers: int) -> None:
    """Render the pairs ``todo`` of preset ``name`` into ``out_dir`` (``workers`` processes), their
    metadata into ``metas`` by pair index."""
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=desc, unit="pair")
    try:
        if workers == 1 or len(todo) <= 1:
            for ident in todo:
                metas[ident["index"]] = _render_and_write((name, out_dir, ident))
                if bar is not None:
                    bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                     initializer=_worker_init) as ex:
                jobs = [(name, out_dir, ident) for ident in todo]
                for ident, meta in zip(todo, ex.map(_render_and_write, jobs, chunksize=4)):
                    metas[ident["index"]] = meta
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()


def _record(out_dir: Path, i: int, meta: dict[str, Any], name: str, seed: int, texture_split: str,
            image_scale: float) -> PairRecord:
    """The manifest record of rendered pair ``i`` from its metadata."""
    p1, p2, pm = _paths(out_dir, i)
    return PairRecord(
        image1=p1,
        image2=p2,
        F=np.asarray(meta["F"], np.float64),
        K1=np.asarray(meta["K1"], np.float64),
        K2=np.asarray(meta["K2"], np.float64),
        R=np.asarray(meta["R"], np.float64),
        t=np.asarray(meta["t"], np.float64),
        matches=pm,
        extra={
            "preset": name,
            "seed": int(seed),
            "index": i,
            "drive": int(meta["drive"]),
            "kind": synthetic.pair_kind(name, seed, i),
            "texture_split": texture_split,
            "image_scale": float(image_scale),
            "width": int(meta["width"]),
            "height": int(meta["height"]),
        },
    )


def render_set(
    preset: str,
    num: int,
    seed: int,
    out_dir: str | os.PathLike[str],
    texture_split: str = "train",
    image_scale: float = 1.0,
    progress: bool = True,
    workers: int = 1,
    *,
    max_points: int = 1000,
    num_queries: int = 2000,
) -> Path:
    """Renders pairs ``0 .. num-1`` of ``(preset, seed)`` into ``out_dir`` (resumable).

    Args:
      preset: a name of :data:`synthetic.PRESETS`.
      num: number of pairs (>= 0).
      seed: set seed (non-negative int).
      out_dir: output folder (created).
      texture_split: texture pool, ``"train"``, ``"val"`` or ``"test"``.
      image_scale: render scale relative to the preset's native size.
      progress: show a tqdm bar.
      workers: processes (1: render in this process).
      max_points, num_queries: see :func:`synthetic.render_pair`.

    Returns:
      the path of ``out_dir/pairs.jsonl``. A finished set with the same parameters is reused as
      it is; otherwise pairs already on disk with the same parameters are kept and the rest are
      rendered.
    """
    name = synthetic.get_preset(preset).name
    if name not in synthetic.PRESETS or synthetic.PRESETS[name] != synthetic.get_preset(preset):
        raise ValueError(f"render_set: preset must be one of {sorted(synthetic.PRESETS)} (by name), got {preset!r}")
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
        raise ValueError(f"render_set: num must be a non-negative int, got {num!r}")
    if texture_split not in SPLITS:
        raise ValueError(f"render_set: texture_split must be one of {list(SPLITS)}, got {texture_split!r}")
    if workers < 1:
        raise ValueError(f"render_set: workers must be >= 1, got {workers}")
    check_ids(seed, 0)
    scaled_size(synthetic.PRESETS[name], image_scale)  # validates image_scale
    out_dir = Path(out_dir)
    params = {
        "preset": name,
        "num": int(num),
        "seed": int(seed),
        "texture_split": texture_split,
        "image_scale": float(image_scale),
        "max_points": int(max_points),
        "num_queries": int(num_queries),
    }
    manifest = out_dir / _MANIFEST
    if is_complete(out_dir, **params):
        return manifest
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in (out_dir / _MARKER, manifest):  # describes another parameter set
        stale.unlink(missing_ok=True)

    idents = [_identity(name, seed, i, texture_split, image_scale, max_points, num_queries) for i in range(num)]
    metas: dict[int, dict[str, Any]] = {}
    todo = []
    for ident in idents:
        meta = _existing_pair(out_dir, ident)
        if meta is None:
            todo.append(ident)
        else:
            metas[ident["index"]] = meta

    _render_missing(name, out_dir, todo, metas, desc=f"render {name} {texture_split} -> {out_dir}",
                    progress=progress, workers=workers)

    records = [_record(out_dir, ident["index"], metas[ident["index"]], name, seed, texture_split, image_scale)
               for ident in idents]
    write_manifest(manifest, records)
    marker = dict(params, version=RENDER_FORMAT_VERSION)
    atomic_write_json(out_dir / _MARKER, marker, sort_keys=True, newline=True)
    return manifest


def render_splits(
    preset: str,
    seed: int,
    cache_root: str | os.PathLike[str],
    sizes: Sequence[int] = (1600, 200, 200),
    image_scale: float = 1.0,
    progress: bool = True,
    workers: int = 1,
) -> dict[str, Path]:
    """Renders (or reuses) the train / val / test sets of a preset.

    Split ``s`` goes to ``cache_root/<preset>_s<seed>_x<scale>/<s>/`` with set seed
    :func:`split_seed` ``(seed, s)`` and ``texture_split = s`` (so test scenes use textures never
    seen in training). A split of size 0 is skipped.

    Args:
      preset: a name of :data:`synthetic.PRESETS`.
      seed: base seed (non-negative int).
      cache_root: cache folder.
      sizes: ``(num_train, num_val, num_test)``.
      image_scale, progress, workers: see :func:`render_set`.

    Returns:
      ``{split: manifest path}`` for the splits of non-zero size.
    """
    name = synthetic.get_preset(preset).name
    if len(sizes) != 3:
        raise ValueError(f"render_splits: sizes must be (num_train, num_val, num_test), got {sizes!r}")
    root = Path(cache_root) / f"{name}_s{int(seed)}_x{float(image_scale):g}"
    out = {}
    for split, n in zip(SPLITS, sizes):
        if int(n) <= 0:
            continue
        out[split] = render_set(
            name, int(n), split_seed(seed, split), root / split, texture_split=split,
            image_scale=image_scale, progress=progress, workers=workers,
        )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (see the module docstring). Returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m fmat_jax.data.render",
        description="Render a synthetic stereo set (images, GT matches, pairs.jsonl).",
    )
    parser.add_argument("--preset", required=True, choices=sorted(synthetic.PRESETS), help="synthetic preset")
    parser.add_argument("--num", required=True, type=int, help="number of pairs")
    parser.add_argument("--seed", type=int, default=0, help="set seed (non-negative)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--split", default="train", choices=SPLITS, help="texture pool")
    parser.add_argument("--scale", type=float, default=1.0, help="image scale relative to the native size")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--max-points", type=int, default=1000, help="GT correspondences per pair")
    parser.add_argument("--num-queries", type=int, default=2000, help="dense query points per pair")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.num < 0:
        parser.error(f"--num: expected a non-negative integer, got {args.num}")
    if args.seed < 0:
        parser.error(f"--seed: expected a non-negative integer, got {args.seed}")
    if not (0 < args.scale <= 4):
        parser.error(f"--scale: expected a number in (0, 4], got {args.scale}")
    if args.workers < 1:
        parser.error(f"--workers: expected >= 1, got {args.workers}")
    manifest = render_set(
        args.preset, args.num, args.seed, args.out, texture_split=args.split, image_scale=args.scale,
        progress=not args.no_progress, workers=args.workers, max_points=args.max_points,
        num_queries=args.num_queries,
    )
    print(manifest)
    return 0


if __name__ == "__main__":
    sys.exit(main())
