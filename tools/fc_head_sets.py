"""The sets of ``tools/paper_head_expressiveness.py``: real manifests and synthetic presets as
pairs with their correspondences (GT matches, or virtual points on the GT epipolar lines), and the
heads' [-1, 1] coordinates (``to_unit``, ``head_F``, ``pixel_F``) with the M_ED of an F on a pair."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fmat_jax.data import synthetic
from fmat_jax.data.manifest import PairRecord, load_matches, read_manifest
from fmat_jax.data.npgeom import (
    normalize_maxabs_np,
    symmetric_epipolar_sq,
)
from fmat_jax.data.render import split_seed

ROOT = Path(__file__).resolve().parents[1]
REALDATA = ROOT.parent / "shared" / "realdata"
# real set -> the manifest whose pairs give its prior (its training split; pairs.jsonl has none)
REAL_SETS = {
    "kitti_train": "kitti_train", "kitti_val": "kitti_train", "kitti_test": "kitti_train",
    "tum_train": "tum_train", "tum_val": "tum_train", "tum_test": "tum_train",
    "photos_train": "photos_train", "pairs": "pairs",
}
SYNTHETIC_SETS = ("kitti_stereo", "kitti_odometry", "tum_indoor", "walkaround")
DEFAULT_SETS = tuple(REAL_SETS) + SYNTHETIC_SETS
MAX_POINTS = 200  # correspondences per pair (the first of the GT matches; the virtual grid has 200)


@dataclasses.dataclass
class Pair:
    """One pair: ``F`` (3, 3) in stored pixels, sizes ``(W, H)``, correspondences ``(N, 2)``."""

    F: np.ndarray
    size1: tuple[int, int]
    size2: tuple[int, int]
    pts1: np.ndarray | None = None
    pts2: np.ndarray | None = None
    points: str = "virtual"


# ----------------------------------------------------------------------------- data


def _image_size(record: PairRecord, key: str) -> tuple[int, int]:
    if key in record.extra:
        return tuple(int(v) for v in record.extra[key])
    from PIL import Image

    with Image.open(record.image1 if key == "size1" else record.image2) as im:
        return int(im.size[0]), int(im.size[1])


def load_real(name: str, realdata: Path) -> list[Pair]:
    """The pairs of ``realdata/<name>.jsonl`` (their F and image sizes; no pixels are read)."""
    recs = read_manifest(realdata / f"{name}.jsonl", check_files=False)
    out = []
    for r in recs:
        p = Pair(r.F, _image_size(r, "size1"), _image_size(r, "size2"))
        if r.matches is not None and Path(r.matches).is_file():
            m = load_matches(r)
            p.pts1, p.pts2, p.points = m["points1"], m["points2"], "gt"
        out.append(p)
    return out


def load_synthetic(preset: str, split: str, num: int, cache: Path | None) -> list[Pair]:
    """``num`` pairs of the preset's split as ``render_splits`` draws them (seed 0), without rendering.

    The cameras come from ``synthetic.pair_geometry``; where ``cache/<preset>_s0_x1/<split>`` holds
    a render of the same pairs (checked: the same F), its GT matches are used.
    """
    seed = split_seed(0, split)
    manifest = None if cache is None else cache / f"{preset}_s0_x1" / split / "pairs.jsonl"
    recs = read_manifest(manifest, check_files=False) if manifest is not None and manifest.is_file() else []
    out = []
    for i in range(num):
        g = synthetic.pair_geometry(preset, seed, i)
        p = Pair(g["F"], tuple(g["size"]), tuple(g["size"]))
        if i < len(recs) and recs[i].matches is not None and np.allclose(recs[i].F, g["F"], atol=1e-12):
            m = load_matches(recs[i])
            p.pts1, p.pts2, p.points = m["points1"], m["points2"], "gt"
        out.append(p)
    return out


def load_set(name: str, realdata: Path, cache: Path | None, num_synthetic: int) -> tuple[list[Pair], list[Pair]]:
    """``(pairs, prior_pairs)``: a set's (test) pairs and the training pairs of its prior."""
    if name in REAL_SETS:
        return load_real(name, realdata), load_real(REAL_SETS[name], realdata)
    if name in SYNTHETIC_SETS:
        return (load_synthetic(name, "test", num_synthetic, cache),
                load_synthetic(name, "train", num_synthetic, None))
    raise ValueError(f"--sets: unknown set {name!r}; expected among {list(DEFAULT_SETS)}")


def _segment_in_box(line: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray] | None:
    """End points of the part of ``a x + b y + c = 0`` inside ``[0, w−1] × [0, h−1]`` (None if none)."""
    a, b, c = line
    pts = []
    if abs(b) > 1e-300:
        for x in (0.0, w - 1.0):
            pts.append((x, -(a * x + c) / b))
    if abs(a) > 1e-300:
        for y in (0.0, h - 1.0):
            pts.append((-(b * y + c) / a, y))
    eps = 1e-9 * max(w, h)
    pts = [p for p in pts if -eps <= p[0] <= w - 1 + eps and -eps <= p[1] <= h - 1 + eps]
    if len(pts) < 2:
        return None
    pts = np.asarray(pts)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return pts[i], pts[j]


def virtual_points(pair: Pair, rng: np.random.Generator, grid: tuple[int, int] = (20, 10)) -> None:
    """Fill ``pair.pts1/pts2`` with exact virtual correspondences of its F (in place)."""
    (w1, h1), (w2, h2) = pair.size1, pair.size2
    xs, ys = np.meshgrid(np.linspace(0, w1 - 1, grid[0]), np.linspace(0, h1 - 1, grid[1]))
    p1, p2 = [], []
    for x, y in zip(xs.ravel(), ys.ravel()):
        seg = _segment_in_box(pair.F @ np.array([x, y, 1.0]), w2, h2)
        if seg is None:
            continue
        a, b = seg
        p1.append((x, y))
        p2.append(a + rng.uniform() * (b - a))
    pair.pts1, pair.pts2 = np.asarray(p1, np.float64).reshape(-1, 2), np.asarray(p2, np.float64).reshape(-1, 2)


# ----------------------------------------------------------------------------- geometry


def to_unit(size: Sequence[int]) -> np.ndarray:
    """``T`` of ``models.coords.normalization_matrix``: pixels of a ``(W, H)`` image onto [-1, 1]² (float64)."""
    sx, sy = 2.0 / size[0], 2.0 / size[1]
    return np.array([[sx, 0.0, 0.5 * sx - 1.0], [0.0, sy, 0.5 * sy - 1.0], [0.0, 0.0, 1.0]])


def head_F(pair: Pair) -> np.ndarray:
    """``F_n = T2⁻ᵀ F T1⁻¹`` (the head's coordinates), max-abs normalized."""
    return normalize_maxabs_np(np.linalg.inv(to_unit(pair.size2)).T @ pair.F @ np.linalg.inv(to_unit(pair.size1)))


def pixel_F(pair: Pair, Fn: np.ndarray) -> np.ndarray:
    return to_unit(pair.size2).T @ Fn @ to_unit(pair.size1)


def m_ed(pair: Pair, F: np.ndarray) -> float:
    return float(np.mean(symmetric_epipolar_sq(F, pair.pts1, pair.pts2)))
