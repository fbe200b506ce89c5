"""The pairs an evaluation runs on: which records (:func:`load_eval_records`), checked readable up
front (:func:`check_pairs_readable`), loaded as stored (:func:`native_pair`) or resized to the model
input (:func:`input_pair`), and image sizes read from file headers (:func:`image_file_size`)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import ml_collections
import numpy as np

from fmat_jax.data.examples import load_native
from fmat_jax.data.features import read_gray, resize_gray
from fmat_jax.data.gt_matches import ensure_gt_matches
from fmat_jax.data.manifest import PairRecord, load_matches, pair_label, read_manifest
from fmat_jax.data.npgeom import normalize_maxabs_np, rescale_fundamental_np, resize_matrix_np, transform_points_np
from fmat_jax.data.sources import load_splits
from fmat_jax.evaluation.settings import eval_settings

__all__ = ["EvalPair", "native_pair", "input_pair", "load_eval_records", "check_pairs_readable", "image_file_size"]

@dataclasses.dataclass
class EvalPair:
    """One pair at one resolution, everything in the pixels of ``image1`` / ``image2``.

    Attributes:
      index: position of the pair in the evaluated list (also the NSGD key).
      label: ``"<image1> | <image2>"`` (file names with their folder), for the per-pair dump.
      image1, image2: ``(H_i, W_i)`` gray, uint8 (native) or float32 in [0, 1] (input).
      F: ``(3, 3)`` float64 F_gt, max-abs normalized.
      points1, points2: ``(n, 2)`` float64 GT correspondences (``n <= data.num_points``).
      K1, K2, R, t: pose (``(3, 3)``, ``(3, 3)``, ``(3, 3)``, ``(3,)``) or None.
      size1, size2: ``(W, H)`` of each image.
    """

    index: int
    label: str
    image1: np.ndarray
    image2: np.ndarray
    F: np.ndarray
    points1: np.ndarray
    points2: np.ndarray
    K1: np.ndarray | None
    K2: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    size1: tuple[int, int]
    size2: tuple[int, int]

    @property
    def has_pose(self) -> bool:
        return all(v is not None for v in (self.K1, self.K2, self.R, self.t))


def native_pair(record: PairRecord, index: int, num_points: int) -> EvalPair:
    """The pair as stored (:func:`fmat_jax.data.examples.load_native`), first ``num_points`` GT points."""
    d = load_native(record)
    n = int(num_points)
    return EvalPair(
        index=int(index), label=pair_label(record.image1, record.image2), image1=d["image1"], image2=d["image2"],
        F=normalize_maxabs_np(d["F"]), points1=d["points1"][:n], points2=d["points2"][:n],
        K1=d["K1"], K2=d["K2"], R=d["R"], t=d["t"],
        size1=tuple(d["size1"]), size2=tuple(d["size2"]),
    )


def input_pair(pair: EvalPair, image_size: Sequence[int]) -> EvalPair:
    """``pair`` resized to the model input ``image_size = (H, W)``; F, points, K mapped by ``S``."""
    H, W = (int(v) for v in image_size)
    S1 = resize_matrix_np(pair.size1, (W, H))
    S2 = resize_matrix_np(pair.size2, (W, H))
    return EvalPair(
        index=pair.index, label=pair.label,
        image1=resize_gray(pair.image1, W, H), image2=resize_gray(pair.image2, W, H),
        F=normalize_maxabs_np(rescale_fundamental_np(pair.F, S1, S2)),
        points1=transform_points_np(S1, pair.points1), points2=transform_points_np(S2, pair.points2),
        K1=S1 @ pair.K1 if pair.K1 is not None else None, K2=S2 @ pair.K2 if pair.K2 is not None else None,
        R=pair.R, t=pair.t, size1=(W, H), size2=(W, H),
    )


def load_eval_records(config: ml_collections.ConfigDict, manifest: str | os.PathLike | None = None,
                      splits: Mapping[str, list[PairRecord]] | None = None,
                      num_pairs: int | None = None) -> list[PairRecord]:
    """The pairs to evaluate: ``manifest`` if given, else split ``config.eval.split`` of ``config.data``.

    Records of a manifest that have no ``matches`` get GT correspondences built by
    :func:`fmat_jax.data.gt_matches.ensure_gt_matches` into ``<data.cache_dir>/gt_matches``
    (threshold ``data.gt_threshold``, ``data.gt_num`` points, seed ``data.seed``). Only the first
    ``num_pairs`` (default ``config.eval.num_pairs``) are kept when it is positive. Every image
    and GT-match file of the kept pairs is read once here (:func:`check_pairs_readable`), so an
    unreadable one stops the evaluation before it starts, not in the middle of it.

    Raises:
      FileNotFoundError / ValueError: from the manifest reader or the data sources, or an image /
        matches file that cannot be read, naming the file.
    """
    e = eval_settings(config)
    if manifest is not None:
        records = read_manifest(manifest)
        d = config.data
        records = ensure_gt_matches(
            records, Path(d.get("cache_dir", "data_cache")) / "gt_matches",
            threshold=float(d.get("gt_threshold", 0.1)), num=int(d.get("gt_num", 40)),
            seed=int(d.get("seed", 0)), progress=True,
        )
        where = str(manifest)
    else:
        splits = splits if splits is not None else load_splits(config.data)
        records = list(splits[e["split"]])
        where = f"split {e['split']!r} of data source {config.data.source!r}"
    if not records:
        raise ValueError(f"{where}: no pairs to evaluate")
    n = int(e["num_pairs"] if num_pairs is None else num_pairs)
    records = records[:n] if n > 0 else records
    check_pairs_readable(records, where)
    return records


def check_pairs_readable(records: Sequence[PairRecord], where: str = "pairs") -> None:
    """Decode every image (once per file) and load every GT-match file of ``records``.

    Raises:
      ValueError: listing the unreadable files (pair index, label, field, reason), at most 10.
    """
    seen: dict[Path, str | None] = {}
    bad = []
    for i, record in enumerate(records):
        for field in ("image1", "image2", "matches"):
            path = getattr(record, field)
            if path is None:
                continue
            if path not in seen:
                try:
                    if field == "matches":
                        load_matches(path)
                    else:
                        read_gray(path)
                    seen[path] = None
                except (OSError, ValueError) as exc:
                    seen[path] = str(exc)
            if seen[path] is not None:
                bad.append(f"pair {i} ({pair_label(record.image1, record.image2)}) {field}: {seen[path]}")
    if bad:
        raise ValueError(f"{where}: {len(bad)} file(s) of the pairs to evaluate cannot be read; fix or remove "
                         f"those pairs: " + "; ".join(bad[:10]) + ("; ..." if len(bad) > 10 else ""))


_SIZE_CACHE: dict[str, tuple[int, int]] = {}


def image_file_size(path: Path) -> tuple[int, int]:
    """``(W, H)`` of an image file from its header (PIL, lazy), falling back to decoding it."""
    key = str(path)
    if key not in _SIZE_CACHE:
        try:
            from PIL import Image

            with Image.open(path) as im:
                _SIZE_CACHE[key] = (int(im.size[0]), int(im.size[1]))
        except Exception:  # not a format PIL knows: decode it
            img = read_gray(path)
            _SIZE_CACHE[key] = (int(img.shape[1]), int(img.shape[0]))
    return _SIZE_CACHE[key]
