"""Config → train / val / test lists of :class:`PairRecord`, for every data source.

``data_cfg`` is an ``ml_collections.ConfigDict`` (or any object with attributes); fields not
set take the defaults below.

=================  ============================================================================
all sources        ``source`` ("synthetic" | "manifest" | "kitti_raw" | "fmbench"), ``seed`` (0),
                   ``num_train`` / ``num_val`` / ``num_test`` (1600 / 200 / 200; real sources keep
                   at most that many, evenly spaced), ``cache_dir`` ("cache"), ``progress`` (True)
synthetic          ``preset``, ``image_scale`` (1.0), ``render_workers`` (1): rendered (or reused)
                   by ``render.render_splits`` into ``cache_dir``. ``preset = "a+b"`` mixes
                   presets: every split takes ``num // k`` pairs of each of the ``k`` presets
                   (the first ones get the remainder), interleaved a, b, a, b, …; they are the
                   same pairs as the first ones of each preset's own set (same cache)
manifest           ``manifest_train`` / ``manifest_val`` / ``manifest_test`` (unset or "" → empty)
kitti_raw          ``root``, ``date``, ``drives`` (list → split by ``split_fractions``, or a dict
                   ``{split: [drives]}``), ``mode`` ("stereo" | "temporal"), ``step`` (1),
                   ``cams`` ((0, 1), stereo), ``cam`` (0, temporal), ``frame_stride`` (1),
                   ``split_fractions`` ((0.8, 0.1, 0.1))
fmbench            ``root`` (FM-Bench's ``Dataset`` folder), ``dataset`` ("TUM", ...),
                   ``split_fractions`` ((0, 0, 1): all test), ``one_based`` (False)
real sources       ``gt_threshold`` (0.1 px²), ``gt_num`` (40), ``gt_workers`` (1):
                   :func:`ensure_gt_matches` into ``<cache_dir>/gt_matches``
=================  ============================================================================

Real data is split by group (KITTI drive, FM-Bench subset), so frames of one sequence never
land in two splits.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fmat_jax.data.fmbench import read_fmbench
from fmat_jax.data.gt_matches import ensure_gt_matches
from fmat_jax.data.kitti import kitti_stereo_pairs, kitti_temporal_pairs
from fmat_jax.data.manifest import PairRecord, read_manifest

__all__ = ["SOURCES", "SPLITS", "load_splits", "split_groups", "subsample_evenly"]

log = logging.getLogger(__name__)

SOURCES = ("synthetic", "manifest", "kitti_raw", "fmbench")
SPLITS = ("train", "val", "test")
_DEFAULT_SIZES = {"train": 1600, "val": 200, "test": 200}


def _get(cfg: Any, name: str, default: Any = None) -> Any:
    if isinstance(cfg, Mapping):
        value = cfg.get(name, default)
        return default if value is None else value
    try:
        value = getattr(cfg, name)
    except (AttributeError, KeyError):
        return default
    return default if value is None else value


def _sizes(cfg: Any) -> dict[str, int]:
    return {s: int(_get(cfg, f"num_{s}", _DEFAULT_SIZES[s])) for s in SPLITS}


def _fractions(cfg: Any, default: Sequence[float]) -> tuple[float, float, float]:
    fr = tuple(float(x) for x in _get(cfg, "split_fractions", default))
    if len(fr) != 3 or any(x < 0 for x in fr) or sum(fr) <= 0:
        raise ValueError(f"data.split_fractions: expected three non-negative numbers (train, val, test), got {fr}")
    s = sum(fr)
    return fr[0] / s, fr[1] / s, fr[2] / s


def subsample_evenly(records: Sequence[PairRecord], num: int) -> list[PairRecord]:
    """At most ``num`` records, evenly spaced over the list (all when there are fewer)."""
    records = list(records)
    if num < 0 or len(records) <= num:
        return records
    if num == 0:
        return []
    idx = np.unique(np.round(np.linspace(0, len(records) - 1, num)).astype(int))
    return [records[i] for i in idx]


def split_groups(groups: Mapping[str, Sequence[PairRecord]], fractions: Sequence[float]) -> dict[str, list[PairRecord]]:
    """Assign whole groups (in the given order) to train / val / test by pair-count fractions.

    A group goes to the split whose cumulative fraction interval contains the group's middle
    pair, so the result is deterministic, keeps groups whole and approximates ``fractions``.
    """
    total = sum(len(g) for g in groups.values())
    out: dict[str, list[PairRecord]] = {s: [] for s in SPLITS}
    if total == 0:
        return out
    bounds = np.cumsum(fractions)
    seen = 0
    for name, recs in groups.items():
        mid = (seen + len(recs) / 2.0) / total
        k = int(min(np.searchsorted(bounds, mid, side="right"), 2))
        out[SPLITS[k]].extend(recs)
        seen += len(recs)
    return out


def _gt(cfg: Any, splits: dict[str, list[PairRecord]]) -> dict[str, list[PairRecord]]:
    cache = Path(_get(cfg, "cache_dir", "cache")) / "gt_matches"
    kw = dict(
        threshold=float(_get(cfg, "gt_threshold", 0.1)),
        num=int(_get(cfg, "gt_num", 40)),
        seed=int(_get(cfg, "seed", 0)),
        progress=bool(_get(cfg, "progress", True)),
        workers=int(_get(cfg, "gt_workers", 1)),
    )
    return {s: ensure_gt_matches(r, cache, **kw) if r else [] for s, r in splits.items()}


def _interleave(lists: Sequence[list]) -> list:
    """Round-robin merge ``[a0, b0, a1, b1, …]`` of lists of any lengths (the rest of the longer ones last)."""
    out = []
    for i in range(max((len(x) for x in lists), default=0)):
        out.extend(x[i] for x in lists if i < len(x))
    return out


def synthetic_presets(preset: Any) -> list[str]:
    """The preset names of ``data.preset``: one name, or several joined by ``+`` (a mixed set).

    Raises:
      ValueError: an empty or repeated name, or one that is not a preset (naming the known ones).
    """
    from fmat_jax.data.synthetic import get_preset

    names = [n.strip() for n in str(preset).split("+")]
    if any(not n for n in names) or len(set(names)) != len(names):
        raise ValueError(f"data.preset: expected a preset name or distinct names joined by '+', got {preset!r}")
    for n in names:
        try:
            get_preset(n)
        except ValueError as e:
            raise ValueError(f"data.preset {preset!r}: {e}") from None
    return names


def _synthetic(cfg: Any) -> dict[str, list[PairRecord]]:
    from fmat_jax.data.render import render_splits  # heavy; only needed here

    sizes = _sizes(cfg)
    preset = _get(cfg, "preset")
    if preset is None:
        raise ValueError("data.preset: required for source 'synthetic'")
    names = synthetic_presets(preset)
    k = len(names)
    per_preset = []
    for i, name in enumerate(names):
        n = {s: sizes[s] // k + (1 if i < sizes[s] % k else 0) for s in SPLITS}
        manifests = render_splits(
            name,
            int(_get(cfg, "seed", 0)),
            Path(_get(cfg, "cache_dir", "cache")),
            sizes=tuple(n[s] for s in SPLITS),
            image_scale=float(_get(cfg, "image_scale", 1.0)),
            progress=bool(_get(cfg, "progress", True)),
            workers=int(_get(cfg, "render_workers", 1)),
        )
        per_preset.append({s: read_manifest(manifests[s]) if s in manifests and n[s] > 0 else [] for s in SPLITS})
    return {s: _interleave([p[s] for p in per_preset]) for s in SPLITS}


def _manifest(cfg: Any) -> dict[str, list[PairRecord]]:
    sizes = _sizes(cfg)
    out = {}
    for s in SPLITS:
        p = _get(cfg, f"manifest_{s}", None)
        out[s] = subsample_evenly(read_manifest(p), sizes[s]) if p else []
    return _gt(cfg, out)


def _kitti(cfg: Any) -> dict[str, list[PairRecord]]:
    root, date = _get(cfg, "root"), _get(cfg, "date")
    drives = _get(cfg, "drives")
    if not root or not date or not drives:
        raise ValueError(f"data.root, data.date, data.drives: required for source 'kitti_raw', got {root!r}, {date!r}, {drives!r}")
    mode = _get(cfg, "mode", "stereo")
    if mode not in ("stereo", "temporal"):
        raise ValueError(f"data.mode: expected 'stereo' or 'temporal', got {mode!r}")
    stride = max(1, int(_get(cfg, "frame_stride", 1)))

    def pairs(drive: Any) -> list[PairRecord]:
        if mode == "stereo":
            recs = kitti_stereo_pairs(root, date, drive, cams=tuple(_get(cfg, "cams", (0, 1))))
        else:
            recs = kitti_temporal_pairs(root, date, drive, cam=int(_get(cfg, "cam", 0)), step=int(_get(cfg, "step", 1)))
        return recs[::stride]

    if isinstance(drives, Mapping) or hasattr(drives, "items"):
        unknown = sorted(set(drives.keys()) - set(SPLITS))
        if unknown:
            raise ValueError(f"data.drives: unknown split(s) {unknown}; expected keys among {SPLITS}")
        splits = {s: [r for d in drives.get(s, ()) or () for r in pairs(d)] for s in SPLITS}
    else:
        drives = [drives] if isinstance(drives, (str, int)) else list(drives)
        groups = {str(d): pairs(d) for d in drives}
        splits = split_groups(groups, _fractions(cfg, (0.8, 0.1, 0.1)))
    sizes = _sizes(cfg)
    return _gt(cfg, {s: subsample_evenly(r, sizes[s]) for s, r in splits.items()})


def _fmbench(cfg: Any) -> dict[str, list[PairRecord]]:
    root, name = _get(cfg, "root"), _get(cfg, "dataset")
    if not root or not name:
        raise ValueError(f"data.root and data.dataset: required for source 'fmbench', got {root!r}, {name!r}")
    recs = read_fmbench(Path(root) / name, one_based=bool(_get(cfg, "one_based", False)))
    groups: dict[str, list[PairRecord]] = {}
    for r in recs:
        groups.setdefault(r.extra["subset"], []).append(r)
    splits = split_groups(groups, _fractions(cfg, (0.0, 0.0, 1.0)))
    sizes = _sizes(cfg)
    return _gt(cfg, {s: subsample_evenly(r, sizes[s]) for s, r in splits.items()})


_LOADERS = {"synthetic": _synthetic, "manifest": _manifest, "kitti_raw": _kitti, "fmbench": _fmbench}


def load_splits(data_cfg: Any, require: Sequence[str] = ()) -> dict[str, list[PairRecord]]:
    """Records of every split for a data config (see the module docstring for the fields).

    Args:
      data_cfg: the ``data`` section of a config.
      require: splits that must be non-empty (training passes ``("train", "val")``).
    Returns:
      ``{"train": [...], "val": [...], "test": [...]}`` (a missing split is an empty list).
    Raises:
      ValueError: unknown source (listing the valid ones), a missing field, or an empty
        required split.
    """
    source = _get(data_cfg, "source")
    if source not in _LOADERS:
        raise ValueError(f"data.source: expected one of {list(SOURCES)}, got {source!r}")
    splits = _LOADERS[source](data_cfg)
    for s in require:
        if s not in SPLITS:
            raise ValueError(f"require: unknown split {s!r}; expected among {SPLITS}")
        if not splits.get(s):
            raise ValueError(f"data source {source!r}: split '{s}' is empty but required; check the data config")
    log.info("data %s: %s", source, {s: len(r) for s, r in splits.items()})
    return splits
