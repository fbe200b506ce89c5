"""GT correspondences for real pairs, as the paper's evaluation builds them.

SIFT + Lowe ratio test (0.8), keep the matches whose squared symmetric epipolar distance under
``F_gt`` is below a threshold (0.1 px² in the authors' evaluation code), then sample ``N = 40``
of them with a fixed seed. The result is cached as an ``.npz`` (``points1``, ``points2``
float32, plus the counts and parameters) under a cache folder; writes are atomic and nothing is
ever pickled. A pair with fewer consistent matches than asked for keeps all it has, is flagged
(``extra['gt_matches_short'] = True``) and logged; no pair is dropped.

For training on real pairs the same ``.npz`` can also carry sparse matcher targets
(``num_query > 0``): up to ``num_query`` ratio-test matches whose squared symmetric epipolar
distance under ``F_gt`` is below ``query_threshold`` (a looser test than the metric points', so
that blurred or less precisely calibrated sets still give enough), stored as ``query1``,
``query2``, ``query_visible`` (ones) and ``query_sparse = True``: the pipeline then fills the rest
of a training example's queries with points whose target is unknown (``examples.finalize_example``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import io
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmat_jax.data.features import read_gray, sift_matches
from fmat_jax.data.manifest import PairRecord, load_matches
from fmat_jax.data.npgeom import normalize_maxabs_np, symmetric_epipolar_sq
from fmat_jax.io import atomic_write_bytes

__all__ = ["gt_matches_for_pair", "ensure_gt_matches", "cache_path"]

log = logging.getLogger(__name__)

#: bump when the procedure changes so stale caches are not reused
_VERSION = 1


def _pair_key(record: PairRecord, threshold: float, num: int, seed: int, ratio: float, max_features: int,
              num_query: int = 0, query_threshold: float = 1.0) -> str:
    """Stable hash of everything the cached result depends on."""
    st1, st2 = record.image1.stat(), record.image2.stat()
    key = {
        "v": _VERSION,
        "image1": str(record.image1.resolve()),
        "image2": str(record.image2.resolve()),
        "size_mtime": [st1.st_size, st1.st_mtime_ns, st2.st_size, st2.st_mtime_ns],
        "F": [float(x) for x in normalize_maxabs_np(record.F).ravel()],
        "threshold": float(threshold),
        "num": int(num),
        "seed": int(seed),
        "ratio": float(ratio),
        "max_features": int(max_features),
    }
    if num_query > 0:  # keys of caches without matcher targets stay as they were
        key["num_query"] = int(num_query)
        key["query_threshold"] = float(query_threshold)
    return hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()


def cache_path(
    record: PairRecord,
    cache_dir: str | os.PathLike[str],
    threshold: float = 0.1,
    num: int = 40,
    seed: int = 0,
    ratio: float = 0.8,
    max_features: int = 4000,
    num_query: int = 0,
    query_threshold: float = 1.0,
) -> Path:
    """Where :func:`ensure_gt_matches` keeps the ``.npz`` of ``record`` (named by a content hash)."""
    h = _pair_key(record, threshold, num, seed, ratio, max_features, num_query, query_threshold)
    stem = f"{record.image1.parent.name}_{record.image1.stem}__{record.image2.stem}"
    stem = "".join(c if (c.isalnum() or c in "-_.") else "_" for c in stem)[:80]
    return Path(cache_dir) / f"{stem}__{h[:16]}.npz"


def gt_matches_for_pair(
    record: PairRecord,
    threshold: float = 0.1,
    num: int = 40,
    seed: int = 0,
    ratio: float = 0.8,
    max_features: int = 4000,
    num_query: int = 0,
    query_threshold: float = 1.0,
) -> dict[str, np.ndarray]:
    """Compute the GT correspondences of one pair (no caching).

    Args:
      record: the pair; images read at native resolution, ``record.F`` in their pixels.
      threshold: keep matches with squared symmetric epipolar distance < threshold (px²).
      num: sample this many (all when fewer).
      seed: sampling seed; the generator is seeded by ``(seed, hash of the image paths)`` so a
        pair's sample does not depend on its position in a list.
      ratio, max_features: SIFT matching (see :func:`fmat_jax.data.features.sift_matches`).
      num_query: also return up to this many sparse matcher targets (0: none), a random subset
        (same generator) of the matches under ``query_threshold``.
      query_threshold: squared symmetric epipolar distance (px²) below which a match is a target.
    Returns:
      ``points1``, ``points2`` ``(n, 2)`` float32 (``n = min(num, consistent)``, best ratio
      first), ``num_sift`` and ``num_consistent`` (int64 scalars), ``sed`` ``(n,)`` float32
      squared distances of the kept points; with ``num_query > 0`` also ``query1``, ``query2``
      ``(q, 2)`` float32, ``query_visible`` ``(q,)`` ones and ``query_sparse`` (bool scalar).
    """
    img1, img2 = read_gray(record.image1), read_gray(record.image2)
    p1, p2, _ = sift_matches(img1, img2, ratio=ratio, max_features=max_features)
    d = symmetric_epipolar_sq(record.F, p1, p2)
    ok = np.flatnonzero(d < threshold)
    path_hash = int(hashlib.sha1(f"{record.image1.name}|{record.image2.name}".encode()).hexdigest()[:8], 16)
    rng = np.random.default_rng([int(seed), path_hash])
    if len(ok) > num:
        ok = np.sort(rng.choice(ok, size=num, replace=False))  # keep the ratio order
    extra: dict[str, np.ndarray] = {}
    if num_query > 0:
        q = np.flatnonzero(d < query_threshold)
        if len(q) > num_query:
            q = np.sort(rng.choice(q, size=num_query, replace=False))
        extra = {
            "query1": p1[q].astype(np.float32).reshape(-1, 2),
            "query2": p2[q].astype(np.float32).reshape(-1, 2),
            "query_visible": np.ones(len(q), np.float32),
            "query_sparse": np.bool_(True),
        }
    return {**extra,
        "points1": p1[ok].astype(np.float32).reshape(-1, 2),
        "points2": p2[ok].astype(np.float32).reshape(-1, 2),
        "sed": d[ok].astype(np.float32),
        "num_sift": np.int64(len(p1)),
        "num_consistent": np.int64(int(np.sum(d < threshold))),
        "threshold": np.float64(threshold),
    }


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def ensure_gt_matches(
    records: Sequence[PairRecord],
    cache_dir: str | os.PathLike[str],
    threshold: float = 0.1,
    num: int = 40,
    seed: int = 0,
    progress: bool = True,
    *,
    ratio: float = 0.8,
    max_features: int = 4000,
    workers: int = 1,
    num_query: int = 0,
    query_threshold: float = 1.0,
) -> list[PairRecord]:
    """Return ``records`` with ``matches`` set, computing and caching GT matches where missing.

    Records that already have ``matches`` are returned unchanged. For the others the cached
    ``.npz`` (see :func:`cache_path`) is reused when present and valid, otherwise computed
    with :func:`gt_matches_for_pair` and written atomically. Each processed record gets
    ``extra['gt_matches'] = n`` (matches stored); when ``n < num`` also
    ``extra['gt_matches_short'] = True`` and a warning names the pairs. Order and length of
    ``records`` are preserved; the result does not depend on ``workers`` (threads running
    SIFT in parallel; OpenCV releases the GIL). ``num_query``, ``query_threshold``: sparse matcher
    targets stored beside the points (see :func:`gt_matches_for_pair`).
    """
    cache_dir = Path(cache_dir)
    todo = [i for i, r in enumerate(records) if r.matches is None]
    out = list(records)
    if not todo:
        return out
    cache_dir.mkdir(parents=True, exist_ok=True)

    def one(i: int) -> tuple[int, Path, int, bool]:
        rec = records[i]
        path = cache_path(rec, cache_dir, threshold, num, seed, ratio, max_features, num_query, query_threshold)
        if path.is_file():
            try:
                return i, path, int(load_matches(path)["points1"].shape[0]), False
            except ValueError as e:
                log.warning("GT matches: ignoring unreadable cache %s (%s); recomputing", path, e)
        arrays = gt_matches_for_pair(rec, threshold, num, seed, ratio, max_features, num_query, query_threshold)
        _save_npz(path, arrays)
        return i, path, int(arrays["points1"].shape[0]), True

    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc="GT matches", unit="pair", leave=False)
        except ImportError:  # pragma: no cover
            pass
    if workers > 1:
        pool = concurrent.futures.ThreadPoolExecutor(int(workers), thread_name_prefix="fmat-gt")
        results_iter = pool.map(one, todo)
    else:
        pool = None
        results_iter = map(one, todo)
    short: list[str] = []
    computed = 0
    try:
        for i, path, n, fresh in results_iter:
            rec = records[i]
            computed += int(fresh)
            extra = dict(rec.extra)
            extra["gt_matches"] = n
            if n < num:
                extra["gt_matches_short"] = True
                short.append(f"{'/'.join(rec.image1.parts[-3:])} | {'/'.join(rec.image2.parts[-3:])} ({n})")
            out[i] = dataclasses.replace(rec, matches=path, extra=extra)
            if bar is not None:
                bar.update(1)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
    if short:
        log.warning(
            "GT matches: %d of %d pairs have fewer than %d epipolar-consistent SIFT matches "
            "(threshold %g px²); kept and flagged: %s",
            len(short), len(todo), num, threshold, ", ".join(short[:20]) + (" ..." if len(short) > 20 else ""),
        )
    log.info("GT matches: %d computed, %d from cache in %s", computed, len(todo) - computed, cache_dir)
    return out
