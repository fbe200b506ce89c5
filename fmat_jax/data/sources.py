"""Config → train / val / test lists of :class:`PairRecord`, for every data source.

``data_cfg`` is an ``ml_collections.ConfigDict`` (or any object with attributes); fields not
set take the defaults below.

=================  ============================================================================
all sources        ``source`` ("synthetic" | "manifest" | "kitti_raw" | "fmbench" | "kitti_odometry" |
                   "tum_rgbd"), ``seed`` (0),
                   ``num_train`` / ``num_val`` / ``num_test`` (1600 / 200 / 200; real sources keep
                   at most that many, evenly spaced), ``cache_dir`` ("cache"), ``progress`` (True)
synthetic          ``preset``, ``image_scale`` (1.0), ``render_workers`` (1): rendered (or reused)
                   by ``render.render_splits`` into ``cache_dir``. ``preset = "a+b"`` mixes
                   presets: every split takes ``num // k`` pairs of each of the ``k`` presets
                   (the first ones get the remainder), interleaved a, b, a, b, …; they are the
                   same pairs as the first ones of each preset's own set (same cache)
manifest           ``manifest_train`` / ``manifest_val`` / ``manifest_test`` (unset or "" → empty;
                   several manifests joined by ``+`` are read as one split, in that order);
                   ``mix_preset`` ("": none) and ``mix_fraction`` (0.25): that fraction of the
                   training pairs drawn from a synthetic preset's train split (rendered like
                   the synthetic source), the rest from ``manifest_train``
kitti_raw          ``root``, ``date``, ``drives`` (list → split by ``split_fractions``, or a dict
                   ``{split: [drives]}``), ``mode`` ("stereo" | "temporal"), ``step`` (1),
                   ``cams`` ((0, 1), stereo), ``cam`` (0, temporal), ``frame_stride`` (1),
                   ``split_fractions`` ((0.8, 0.1, 0.1))
fmbench            ``root`` (FM-Bench's ``Dataset`` folder), ``dataset`` ("TUM", ...),
                   ``split_fractions`` ((0, 0, 1): all test), ``one_based`` (False)
kitti_odometry     ``root`` (holding ``sequences/`` and ``poses/``), ``sequences`` or
                   ``sequences_<split>`` (see below),
                   ``mode`` ("temporal" | "cross" | "stereo", or several joined by ``+``),
                   ``frame_gaps`` (() → (``step``,)), ``cam`` (0, temporal), ``cams`` ((0, 1),
                   cross / stereo), the pair filters below
tum_rgbd           ``root`` (holding the sequence folders), ``sequences`` (folder names, see
                   below), ``camera`` ("": from the folder name), ``frame_gaps``, ``max_gt_gap_s``
                   (0.05), the pair filters below; undistorted images in
                   ``<cache_dir>/tum_undistorted``
pair filters       ``min_baseline`` (0.015 m), ``max_baseline`` (0: no limit),
                   ``min_rotation_deg`` (0), ``max_rotation_deg`` (0: no limit)
real sources       ``gt_threshold`` (0.1 px²), ``gt_num`` (40), ``gt_workers`` (1):
                   :func:`ensure_gt_matches` into ``<cache_dir>/gt_matches``; for the train split
                   also ``num_query`` sparse matcher targets (verified SIFT matches under
                   ``query_threshold`` px², 1.0) when ``num_query > 0``
=================  ============================================================================

Real data is split by group (KITTI drive, FM-Bench subset), so frames of one sequence never
land in two splits.

KITTI odometry and TUM RGB-D as downloaded (readers: :mod:`fmat_jax.data.kitti_odometry`,
:mod:`fmat_jax.data.tum_rgbd`). KITTI odometry: ``root`` holds ``sequences/NN/image_0/``,
``image_1/``, ``calib.txt``, ``times.txt`` and ``poses/NN.txt`` (GT poses exist for 00–10)::

    --config.data.source=kitti_odometry --config.data.root=/data/kitti/dataset
    --config.data.sequences_train='("00", "02")' --config.data.sequences_val='("05",)'
    --config.data.sequences_test='("07",)' --config.data.mode=temporal+cross
    --config.data.frame_gaps='(1, 2)'

TUM RGB-D: ``root`` holds the extracted sequence folders (``<seq>/rgb.txt``, ``rgb/``,
``groundtruth.txt``); the camera comes from the name ``rgbd_dataset_freiburgN_…``::

    --config.data.source=tum_rgbd --config.data.root=/data/tum
    --config.data.sequences='("rgbd_dataset_freiburg1_desk",)' --config.data.frame_gaps='(2, 5, 10)'
    --config.data.max_rotation_deg=35

``sequences_train`` / ``_val`` / ``_test`` (or ``sequences`` as a dict ``{split: [...]}``) keep whole
sequences per split. ``sequences`` as a list cuts each sequence's time span (``time1`` to
``time2`` of its pairs) at ``split_fractions`` ((0.8, 0.1, 0.1)) in time order: a pair goes to the
split holding both of its frames (pairs across a cut are left out), and frames less than
``split_margin_s`` (0) seconds after a cut are left out.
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

__all__ = ["SOURCES", "SPLITS", "load_splits", "manifest_paths", "split_groups", "subsample_evenly"]

log = logging.getLogger(__name__)

SOURCES = ("synthetic", "manifest", "kitti_raw", "fmbench", "kitti_odometry", "tum_rgbd")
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
    for recs in groups.values():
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
    # sparse matcher targets: training pairs only (val / test keep the metric points alone)
    train_kw = dict(num_query=max(0, int(_get(cfg, "num_query", 0) or 0)),
                    query_threshold=float(_get(cfg, "query_threshold", 1.0)))
    return {s: ensure_gt_matches(r, cache, **kw, **(train_kw if s == "train" else {})) if r else []
            for s, r in splits.items()}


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


def manifest_paths(value: Any) -> list[str]:
    """The manifest files of a ``data.manifest_<split>`` value: one path, or several joined by ``+``
    (a path that exists as given is one path, even if it contains ``+``)."""
    text = str(value or "").strip()
    if not text:
        return []
    if Path(text).exists():
        return [text]
    parts = [p.strip() for p in text.split("+")]
    if any(not p for p in parts):
        raise ValueError(f"data.manifest_*: expected a path or paths joined by '+', got {value!r}")
    return parts


class _Fields:
    """Attribute view of a data config with some fields replaced (for the synthetic mix)."""

    def __init__(self, base: Any, **fields: Any):
        self._base, self._fields = base, fields

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return self._fields[name] if name in self._fields else _get(self._base, name, None)


def _mix_synthetic(cfg: Any, num_real: int) -> list[PairRecord]:
    """Training pairs of ``data.mix_preset`` so that they are ``data.mix_fraction`` of the training set."""
    preset = str(_get(cfg, "mix_preset", "") or "")
    if not preset:
        return []
    f = float(_get(cfg, "mix_fraction", 0.25))
    if not 0.0 < f < 1.0:
        raise ValueError(f"data.mix_fraction: expected a fraction in (0, 1) of synthetic training pairs, got {f}")
    n = int(round(num_real * f / (1.0 - f)))
    if n <= 0:
        return []
    return _synthetic(_Fields(cfg, preset=preset, num_train=n, num_val=0, num_test=0))["train"]


def _manifest(cfg: Any) -> dict[str, list[PairRecord]]:
    sizes = _sizes(cfg)
    out = {}
    for s in SPLITS:
        recs = [r for p in manifest_paths(_get(cfg, f"manifest_{s}", None)) for r in read_manifest(p)]
        out[s] = subsample_evenly(recs, sizes[s]) if recs else []
    out = _gt(cfg, out)
    syn = _mix_synthetic(cfg, len(out["train"])) if out["train"] else []
    if syn:
        log.info("data manifest: %d synthetic %s pairs mixed into %d training pairs", len(syn),
                 _get(cfg, "mix_preset"), len(out["train"]))
        out["train"] = out["train"] + syn
    return out


def _kitti(cfg: Any) -> dict[str, list[PairRecord]]:
    root, date = _get(cfg, "root"), _get(cfg, "date")
    drives = _get(cfg, "drives")
    if not root or not date or not drives:
        raise ValueError(f"data.root, data.date, data.drives: required for source 'kitti_raw', "
                         f"got {root!r}, {date!r}, {drives!r}")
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


def _split_by_time(records: Sequence[PairRecord], fractions: Sequence[float],
                   margin: float) -> dict[str, list[PairRecord]]:
    """Cut the time span of ``records`` (``extra['time1']`` … ``extra['time2']``) at ``fractions``;
    a pair goes to the split holding both of its times, none within ``margin`` s after a cut."""
    out: dict[str, list[PairRecord]] = {s: [] for s in SPLITS}
    if not records:
        return out
    t0 = min(r.extra["time1"] for r in records)
    t1 = max(r.extra["time2"] for r in records)
    cuts = t0 + np.cumsum(fractions)[:2] * (t1 - t0)

    def split_of(t: float) -> int | None:
        k = int(np.searchsorted(cuts, t, side="right"))
        return None if k > 0 and t - cuts[k - 1] < margin else k

    for r in records:
        k = split_of(r.extra["time1"])
        if k is not None and k == split_of(r.extra["time2"]):
            out[SPLITS[k]].append(r)
    return out


def _sequence_splits(cfg: Any, source: str, pairs: Any) -> dict[str, list[PairRecord]]:
    """Splits of a sequence source: whole sequences per split (``data.sequences_<split>``, or
    ``data.sequences`` a dict) or ``data.sequences`` a list, each cut by time."""
    seqs = _get(cfg, "sequences")
    per_split = {s: _get(cfg, f"sequences_{s}", ()) for s in SPLITS}
    if any(per_split.values()):
        if seqs:
            raise ValueError(f"data.sequences and data.sequences_<split>: expected one of the two "
                             f"for source {source!r}, got both ({seqs!r} and {per_split})")
        seqs = {s: [v] if isinstance(v, (str, int)) else list(v) for s, v in per_split.items()}
    if not seqs:
        raise ValueError(f"data.sequences (or data.sequences_train / _val / _test): required "
                         f"for source {source!r}, got {seqs!r}")
    if isinstance(seqs, Mapping) or hasattr(seqs, "items"):
        unknown = sorted(set(seqs.keys()) - set(SPLITS))
        if unknown:
            raise ValueError(f"data.sequences: unknown split(s) {unknown}; expected keys among {SPLITS}")
        splits = {s: [r for q in seqs.get(s, ()) or () for r in pairs(q)] for s in SPLITS}
    else:
        seqs = [seqs] if isinstance(seqs, (str, int)) else list(seqs)
        fr, margin = _fractions(cfg, (0.8, 0.1, 0.1)), float(_get(cfg, "split_margin_s", 0.0))
        splits = {s: [] for s in SPLITS}
        for q in seqs:
            for s, recs in _split_by_time(pairs(q), fr, margin).items():
                splits[s].extend(recs)
    sizes = _sizes(cfg)
    return _gt(cfg, {s: subsample_evenly(r, sizes[s]) for s, r in splits.items()})


def _pair_filters(cfg: Any) -> dict[str, Any]:
    max_b, max_r = float(_get(cfg, "max_baseline", 0.0)), float(_get(cfg, "max_rotation_deg", 0.0))
    return dict(min_baseline=float(_get(cfg, "min_baseline", 0.015)), max_baseline=max_b if max_b > 0 else None,
                min_rotation_deg=float(_get(cfg, "min_rotation_deg", 0.0)),
                max_rotation_deg=max_r if max_r > 0 else None)


def _frame_gaps(cfg: Any) -> tuple[int, ...]:
    gaps = _get(cfg, "frame_gaps", ())
    gaps = (gaps,) if isinstance(gaps, int) else tuple(gaps)
    return tuple(int(g) for g in gaps) or (int(_get(cfg, "step", 1)),)


def _kitti_odometry(cfg: Any) -> dict[str, list[PairRecord]]:
    from fmat_jax.data.kitti_odometry import MODES, kitti_odometry_pairs

    root = _get(cfg, "root")
    if not root:
        raise ValueError(f"data.root: required for source 'kitti_odometry' (the folder holding sequences/ "
                         f"and poses/), got {root!r}")
    mode = str(_get(cfg, "mode", "temporal"))
    modes = tuple(m.strip() for m in mode.split("+"))
    if any(m not in MODES for m in modes) or len(set(modes)) != len(modes):
        raise ValueError(f"data.mode: expected distinct modes among {list(MODES)} joined by '+', got {mode!r}")
    kw = dict(modes=modes, gaps=_frame_gaps(cfg), cam=int(_get(cfg, "cam", 0)),
              cams=tuple(int(c) for c in _get(cfg, "cams", (0, 1))), **_pair_filters(cfg))
    return _sequence_splits(cfg, "kitti_odometry", lambda q: kitti_odometry_pairs(root, q, **kw))


def _tum_rgbd(cfg: Any) -> dict[str, list[PairRecord]]:
    from fmat_jax.data.tum_rgbd import tum_rgbd_pairs

    root = _get(cfg, "root", "")
    kw = dict(cache_dir=Path(_get(cfg, "cache_dir", "cache")), camera=_get(cfg, "camera", "") or None,
              gaps=_frame_gaps(cfg), max_gt_gap=float(_get(cfg, "max_gt_gap_s", 0.05)), **_pair_filters(cfg))
    return _sequence_splits(cfg, "tum_rgbd",
                            lambda q: tum_rgbd_pairs(Path(root) / str(q) if root else Path(str(q)), **kw))


_LOADERS = {"synthetic": _synthetic, "manifest": _manifest, "kitti_raw": _kitti, "fmbench": _fmbench,
            "kitti_odometry": _kitti_odometry, "tum_rgbd": _tum_rgbd}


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
