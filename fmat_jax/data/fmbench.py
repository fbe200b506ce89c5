"""FM-Bench reader (Bian et al., BMVC 2019: TUM, KITTI, Tanks_and_Temples, CPC).

Per dataset folder (e.g. ``FM-Bench/Dataset/TUM``)::

    pairs_with_gt.txt        one line per pair: l r F11 F12 F13 F21 … F33  (x_rᵀ F x_l = 0)
    pairs_which_dataset.txt  one line per pair: the subset folder, with a trailing '/'
    <subset>/Images/%08d.jpg the images, numbered as in pairs_with_gt.txt

(FM-Bench's own Matlab code reads them the same way: ``sprintf('%.8d.jpg', l)`` and
``reshape(F_gts(idx,:), 3, 3)'``, i.e. F row-major.) Image 1 is the left (``l``) image.

FM-Bench runs in Matlab, whose pixel coordinates start at 1. ``one_based=True`` converts an F
given in 1-based pixels to the project's 0-based convention (``F₀ = Tᵀ F₁ T``,
``T = [[1,0,1],[0,1,1],[0,0,1]]``); the default takes F as written.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fmat_jax.data.manifest import PairRecord

__all__ = ["read_fmbench", "FMBENCH_DATASETS"]

FMBENCH_DATASETS = ("TUM", "KITTI", "Tanks_and_Temples", "CPC")


def _read_lines(path: Path) -> list[tuple[int, str]]:
    if not path.is_file():
        raise FileNotFoundError(f"FM-Bench file not found: {path}")
    with path.open("r", encoding="utf-8") as f:
        return [(i, line.strip()) for i, line in enumerate(f, start=1) if line.strip()]


def read_fmbench(
    dataset_dir: str | os.PathLike[str], *, check_files: bool = True, one_based: bool = False
) -> list[PairRecord]:
    """Read one FM-Bench dataset folder.

    Args:
      dataset_dir: folder holding ``pairs_with_gt.txt`` and ``pairs_which_dataset.txt``.
      check_files: raise ``FileNotFoundError`` naming the line when an image is missing.
      one_based: F in the file is in 1-based pixel coordinates (see module docstring).
    Returns:
      records in file order (image1 = l, image2 = r), ``extra`` with ``source``, ``dataset``,
      ``subset``, ``l``, ``r``, ``pair`` (0-based line index among pairs).
    Raises:
      ValueError naming the file and line: a line without 11 numbers, non-integer indices,
      non-finite or all-zero F, different line counts in the two files, an empty file.
    """
    root = Path(dataset_dir)
    gt_path = root / "pairs_with_gt.txt"
    which_path = root / "pairs_which_dataset.txt"
    gt_lines = _read_lines(gt_path)
    which_lines = _read_lines(which_path)
    if not gt_lines:
        raise ValueError(f"{gt_path}: no pairs")
    if len(gt_lines) != len(which_lines):
        raise ValueError(
            f"{gt_path} has {len(gt_lines)} pairs but {which_path} has {len(which_lines)} lines; expected equal"
        )
    T = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    out = []
    for idx, ((ln, line), (wln, subset)) in enumerate(zip(gt_lines, which_lines)):
        where = f"{gt_path} line {ln}"
        vals = line.replace(",", " ").split()
        if len(vals) != 11:
            raise ValueError(f"{where}: expected 11 numbers (l r F11 … F33), got {len(vals)}")
        try:
            nums = [float(v) for v in vals]
        except ValueError as e:
            raise ValueError(f"{where}: non-numeric value ({e})") from None
        l, r = nums[0], nums[1]
        if l != int(l) or r != int(r) or l < 0 or r < 0:
            raise ValueError(f"{where}: image indices must be non-negative integers, got {vals[0]} {vals[1]}")
        F = np.array(nums[2:], np.float64).reshape(3, 3)
        if not np.all(np.isfinite(F)) or not np.any(F != 0):
            raise ValueError(f"{where}: F must be finite and not all zero, got {F.ravel().tolist()}")
        if one_based:
            F = T.T @ F @ T
        sub = subset.split()[0] if subset.split() else ""
        if not sub:
            raise ValueError(f"{which_path} line {wln}: empty subset name")
        sub_dir = root / sub.rstrip("/")
        img1 = sub_dir / "Images" / f"{int(l):08d}.jpg"
        img2 = sub_dir / "Images" / f"{int(r):08d}.jpg"
        if check_files:
            for p in (img1, img2):
                if not p.is_file():
                    raise FileNotFoundError(f"{where} (subset {sub!r} from {which_path} line {wln}): "
                                            f"image not found: {p}")
        out.append(
            PairRecord(
                image1=img1.resolve(),
                image2=img2.resolve(),
                F=F,
                extra={"source": "fmbench", "dataset": root.name, "subset": sub.rstrip("/"),
                       "l": int(l), "r": int(r), "pair": idx},
            )
        )
    return out
