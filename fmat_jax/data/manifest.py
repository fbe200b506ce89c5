"""The plain pair manifest (``pairs.jsonl``) and the pair record every data source produces.

Format (``docs/ARCHITECTURE.md``, "The plain manifest"): one JSON object per line with
``image1``, ``image2`` (paths relative to the manifest file), ``F`` (3×3 nested list, with
``x2ᵀ F x1 = 0`` in pixels of the stored images), optional ``K1``, ``K2``, ``R`` (3×3) and
``t`` (3) with ``X_cam2 = R X_cam1 + t``, optional ``matches`` (relative path of an ``.npz``
holding float arrays ``points1``, ``points2`` of shape (N, 2)), and any extra keys, which are
kept in :attr:`PairRecord.extra`.

Reading validates every line and names the manifest, the line number and the field in every
error, including the geometry (:func:`check_geometry`: K invertible with positive focal lengths,
R a rotation, F of rank 2 and, when K1, K2, R and t are all given, the F of that pose); writing
is atomic (:func:`fmat_jax.io.atomic_write_bytes`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fmat_jax.data.npgeom import skew_np
from fmat_jax.io import atomic_write_bytes, to_jsonable

__all__ = [
    "PairRecord",
    "pair_label",
    "check_pair_label",
    "check_geometry",
    "read_manifest",
    "write_manifest",
    "load_matches",
]

#: keys of a manifest line with a meaning of their own; all others go to ``PairRecord.extra``
RESERVED_KEYS = ("image1", "image2", "F", "K1", "K2", "R", "t", "matches")

#: tolerances of :func:`check_geometry`. Real manifests (KITTI, TUM, COLMAP photos, Strecha,
#: Middlebury) reach 1.4e-12 (R), 6.1e-7 (F rank) and 1.6e-7 (F vs pose); renders 1e-16.
ROTATION_TOL = 1e-4  # max |RᵀR − I| and |det R − 1|
F_RANK_TOL = 1e-4  # σ3 / σ1 of F in the pixel scaling where it is largest
F_POSE_TOL = 1e-3  # ‖E_F − E_pose‖ of unit-norm essential matrices, up to sign
K_COND_MAX = 1e10  # condition number of an intrinsics matrix


def _as_matrix(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``; ``ValueError`` naming ``name`` otherwise."""
    try:
        arr = np.array(value, dtype=np.float64)  # a copy: records never alias caller arrays
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected a numeric array of shape {shape}, got {value!r} ({e})") from None
    if shape == (3,) and arr.shape == (3, 1):
        arr = arr.reshape(3)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class PairRecord:
    """One image pair with its ground-truth geometry.

    Attributes:
      image1, image2: paths of the two images (absolute once read from a manifest).
      F: ``(3, 3)`` float64 fundamental matrix, ``x2ᵀ F x1 = 0`` in pixels of the stored images.
      K1, K2: optional ``(3, 3)`` intrinsics; R: optional ``(3, 3)``; t: optional ``(3,)``
        with ``X_cam2 = R X_cam1 + t``.
      matches: optional path of an ``.npz`` of GT correspondences (see :func:`load_matches`).
      extra: any other fields (dataset name, frame numbers, ...), JSON-serializable.

    Arrays are converted to float64 and checked on construction (``ValueError`` naming the
    field). Records compare by identity (``eq=False``: they hold arrays); use
    ``dataclasses.replace`` to derive a modified copy.
    """

    image1: Path
    image2: Path
    F: np.ndarray
    K1: np.ndarray | None = None
    K2: np.ndarray | None = None
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    matches: Path | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "image1", Path(self.image1))
        set_(self, "image2", Path(self.image2))
        F = _as_matrix(self.F, (3, 3), "F")
        if not np.any(F != 0.0):
            raise ValueError("F: expected a non-zero matrix, got all zeros")
        set_(self, "F", F)
        for name, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3)), ("t", (3,))):
            value = getattr(self, name)
            if value is not None:
                set_(self, name, _as_matrix(value, shape, name))
        if (self.R is None) != (self.t is None):
            raise ValueError(
                "R and t: expected both or neither, got "
                f"R={'set' if self.R is not None else 'missing'}, "
                f"t={'set' if self.t is not None else 'missing'}"
            )
        if self.matches is not None:
            set_(self, "matches", Path(self.matches))
        set_(self, "extra", dict(self.extra))

    @property
    def has_pose(self) -> bool:
        """True when ``K1``, ``K2``, ``R`` and ``t`` are all known."""
        return all(getattr(self, k) is not None for k in ("K1", "K2", "R", "t"))


def f_rank2_residual(F: np.ndarray) -> float:
    """How far ``F`` is from rank 2, independently of the pixel unit: ``max_s σ3/σ1`` of
    ``D F D`` with ``D = diag(s, s, 1)`` over ``s`` in ``[1e-3, 1e5]`` (6 per decade).

    A pixel F mixes entries of order ``1/L²``, ``1/L`` and 1 (``L`` the image size), so its raw
    ``σ3/σ1`` is small for any matrix; the scaling ``s ≈ L`` balances them, and the ratio is
    largest there. Exactly rank 2 gives the rounding of the stored entries (~1e-16).
    Args: ``F`` ``(3, 3)``. Returns: the ratio in ``[0, 1]``.
    """
    F = np.asarray(F, np.float64)
    s = np.logspace(-3, 5, 49)
    d = np.stack([s, s, np.ones_like(s)], axis=1)  # (S, 3)
    sv = np.linalg.svd(d[:, :, None] * F[None] * d[:, None, :], compute_uv=False)  # (S, 3)
    ok = sv[:, 0] > 0
    return float(np.max(sv[ok, 2] / sv[ok, 0])) if ok.any() else 0.0


def f_pose_distance(F: np.ndarray, K1: np.ndarray, K2: np.ndarray, R: np.ndarray, t: np.ndarray) -> float:
    """Distance between ``F`` and the fundamental matrix of the pose, up to scale and sign.

    Compared as essential matrices, ``E_F = K2ᵀ F K1`` and ``E_pose = [t]ₓ R`` (so that pixel
    units and the size of ``t`` drop out), each scaled to unit Frobenius norm:
    ``min(‖E_F − E_pose‖, ‖E_F + E_pose‖)``, in ``[0, √2]``; 1e-3 is about 0.001 rad of epipolar
    line direction in normalized camera coordinates. ``t`` must be non-zero.
    """
    E_f = np.asarray(K2, np.float64).T @ np.asarray(F, np.float64) @ np.asarray(K1, np.float64)
    E_p = skew_np(t) @ np.asarray(R, np.float64)
    a, b = E_f / np.linalg.norm(E_f), E_p / np.linalg.norm(E_p)
    return float(min(np.linalg.norm(a - b), np.linalg.norm(a + b)))


def check_geometry(record: PairRecord) -> None:
    """Check that a record's geometry is one a camera pair can have (what :func:`read_manifest` does).

    * ``K1``, ``K2``: positive focal lengths ``K[0, 0]``, ``K[1, 1]`` and invertible (condition
      number below :data:`K_COND_MAX`);
    * ``R``: a rotation, ``RᵀR = I`` and ``det R = +1`` within :data:`ROTATION_TOL`;
    * ``F``: rank 2 within :data:`F_RANK_TOL` (:func:`f_rank2_residual`);
    * with ``K1``, ``K2``, ``R`` and ``t`` all given: ``t ≠ 0`` and ``F`` the fundamental matrix
      ``K2⁻ᵀ [t]ₓ R K1⁻¹`` of that pose up to scale and sign, within :data:`F_POSE_TOL`
      (:func:`f_pose_distance`).

    Raises:
      ValueError: ``"<field>: expected ..., got ..."`` for the first failed check.
    """
    for name in ("K1", "K2"):
        K = getattr(record, name)
        if K is None:
            continue
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(
                f"{name}: expected positive focal lengths K[0,0], K[1,1], got {K[0, 0]:g}, {K[1, 1]:g} "
                f"(K = {K.tolist()})"
            )
        cond = np.linalg.cond(K)
        if not np.isfinite(cond) or cond > K_COND_MAX:
            raise ValueError(f"{name}: expected an invertible intrinsics matrix, got a singular one "
                             f"(condition number {cond:.3g}, K = {K.tolist()})")
    if record.R is not None:
        R = record.R
        ortho = float(np.abs(R.T @ R - np.eye(3)).max())
        det = float(np.linalg.det(R))
        if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
            raise ValueError(
                f"R: expected a rotation (RᵀR = I and det R = +1 within {ROTATION_TOL:g}), got "
                f"max|RᵀR - I| = {ortho:.3g}, det R = {det:.6g}"
            )
    residual = f_rank2_residual(record.F)
    if residual > F_RANK_TOL:
        raise ValueError(
            f"F: expected a fundamental matrix of rank 2 (sigma3/sigma1 <= {F_RANK_TOL:g} in any pixel "
            f"scaling), got sigma3/sigma1 = {residual:.3g}"
        )
    if record.has_pose:
        if not np.linalg.norm(record.t) > 0:
            raise ValueError("t: expected a non-zero translation (a pure rotation has no fundamental matrix), got 0")
        distance = f_pose_distance(record.F, record.K1, record.K2, record.R, record.t)
        if distance > F_POSE_TOL:
            raise ValueError(
                f"F: expected the fundamental matrix of the pose K1, K2, R, t (K2^-T [t]x R K1^-1 up to "
                f"scale and sign, distance <= {F_POSE_TOL:g}), got distance {distance:.3g}"
            )


def pair_label(image1: str | os.PathLike[str], image2: str | os.PathLike[str]) -> str:
    """How evaluations name a pair (``label`` of a results.json pair row): the last two path
    components of each image, ``"set/a.png | set/b.png"``, the same for a relative or an absolute path."""
    return " | ".join("/".join(Path(p).parts[-2:]) for p in (image1, image2))


def check_pair_label(label: str, image1: str | os.PathLike[str], image2: str | os.PathLike[str], index: int,
                     results: Any, manifest: Any) -> str:
    """The manifest line's :func:`pair_label` (``image1``, ``image2``); ``ValueError`` unless a results pair
    row's ``label`` (empty: not checked) is that of the line of its ``index``: a results file read with
    another manifest (``results``, ``manifest``: the files, for the message)."""
    expected = pair_label(image1, image2)
    if label and label != expected:
        raise ValueError(f"{results}: pair {index} is {label!r}, but line {index + 1} of {manifest} is "
                         f"{expected!r}: not the manifest of these pairs")
    return expected


def _resolve(base: Path, value: Any, where: str, field: str) -> Path:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{where}: field '{field}': expected a non-empty path string, got {value!r}")
    return Path(os.path.abspath(base / value))  # normalizes '..'; absolute values are kept


def read_manifest(
    path: str | os.PathLike[str], *, check_files: bool = True, check_geometry_: bool = True
) -> list[PairRecord]:
    """Read and validate a ``pairs.jsonl`` manifest.

    Args:
      path: the manifest file; relative paths inside it are relative to its folder.
      check_files: raise ``FileNotFoundError`` for a missing image or matches file (default).
      check_geometry_: check every line's K, R, F and their consistency (:func:`check_geometry`,
        default); off only to inspect a manifest that fails it.
    Returns:
      the records in file order, with absolute paths. Blank lines are skipped.
    Raises:
      FileNotFoundError: the manifest, or a file one of its lines names, does not exist (the
        message names the manifest line and the path).
      ValueError: invalid JSON, a line that is not an object, a missing key, a field of the
        wrong shape / non-finite / an all-zero F, or geometry that fails :func:`check_geometry`
        (a singular K, an R that is no rotation, an F of rank 3 or not that of the pose; the
        message names the line and the field).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"manifest not found: {path}")
    base = path.resolve().parent
    records: list[PairRecord] = []
    with path.open("r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{path} line {lineno}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{where}: invalid JSON: {e}") from None
            if not isinstance(obj, dict):
                raise ValueError(f"{where}: expected a JSON object, got {type(obj).__name__}")
            missing = [k for k in ("image1", "image2", "F") if k not in obj]
            if missing:
                raise ValueError(
                    f"{where}: missing key(s) {missing}; expected at least 'image1', 'image2', 'F', "
                    f"found keys {sorted(obj)}"
                )
            image1 = _resolve(base, obj["image1"], where, "image1")
            image2 = _resolve(base, obj["image2"], where, "image2")
            matches = None
            if obj.get("matches") is not None:
                matches = _resolve(base, obj["matches"], where, "matches")
            fields = {k: obj.get(k) for k in ("F", "K1", "K2", "R", "t")}
            extra = {k: v for k, v in obj.items() if k not in RESERVED_KEYS}
            try:
                rec = PairRecord(image1=image1, image2=image2, matches=matches, extra=extra, **fields)
                if check_geometry_:
                    check_geometry(rec)
            except ValueError as e:
                raise ValueError(f"{where}: field {e}") from None
            if check_files:
                for field, p in (("image1", image1), ("image2", image2), ("matches", matches)):
                    if p is not None and not p.is_file():
                        raise FileNotFoundError(f"{where}: field '{field}': file not found: {p}")
            records.append(rec)
    return records


def write_manifest(path: str | os.PathLike[str], records: Iterable[PairRecord]) -> Path:
    """Write ``records`` as a ``pairs.jsonl`` manifest, atomically.

    Paths are written relative to the manifest's folder (``..`` components where needed).
    Arrays are written as nested lists with full float64 precision (``json`` writes ``repr``),
    so :func:`read_manifest` returns the same values. Extra keys may not shadow reserved ones.

    Returns:
      the manifest path.
    """
    path = Path(path)
    base = path.resolve().parent
    lines = []
    for i, rec in enumerate(records):
        where = f"{path} record {i}"
        clash = sorted(set(rec.extra) & set(RESERVED_KEYS))
        if clash:
            raise ValueError(f"{where}: extra keys {clash} clash with reserved manifest keys {list(RESERVED_KEYS)}")

        def rel(p: Path) -> str:
            return Path(os.path.relpath(Path(p).resolve(), base)).as_posix()

        obj: dict[str, Any] = {"image1": rel(rec.image1), "image2": rel(rec.image2), "F": rec.F.tolist()}
        for k in ("K1", "K2", "R", "t"):
            v = getattr(rec, k)
            if v is not None:
                obj[k] = v.tolist()
        if rec.matches is not None:
            obj["matches"] = rel(rec.matches)
        obj.update(to_jsonable(rec.extra, nonfinite="raise", strict=True, where=f"{where} extra"))
        lines.append(json.dumps(obj, allow_nan=False))
    atomic_write_bytes(path, ("\n".join(lines) + ("\n" if lines else "")).encode("utf-8"))
    return path


def _check_points(arrays: Mapping[str, np.ndarray], a: str, b: str, where: str) -> None:
    for k in (a, b):
        x = arrays[k]
        if x.ndim != 2 or x.shape[1] != 2:
            raise ValueError(f"{where}: '{k}': expected shape (N, 2), got {x.shape}")
        if not np.issubdtype(x.dtype, np.floating):
            raise ValueError(f"{where}: '{k}': expected a float array, got dtype {x.dtype}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{where}: '{k}': expected finite values")
    if arrays[a].shape[0] != arrays[b].shape[0]:
        raise ValueError(
            f"{where}: '{a}' and '{b}' must have the same length, got {arrays[a].shape[0]} and {arrays[b].shape[0]}"
        )


def load_matches(record: PairRecord | str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Load and validate a GT-correspondence ``.npz`` (never unpickles).

    Args:
      record: a :class:`PairRecord` with ``matches`` set, or the ``.npz`` path itself.
    Returns:
      every array of the file: at least ``points1``, ``points2`` ``(N, 2)`` float; when present,
      ``depth1`` ``(N,)``, ``query1``, ``query2`` ``(Q, 2)`` and ``query_visible`` ``(Q,)`` are
      validated too.
    Raises:
      ValueError: the record has no matches, the file is not an .npz (zip) or is damaged, an
        array holds Python objects (never unpickled), a key is missing or an array has the wrong
        shape (the message names the file).
      FileNotFoundError: the file does not exist.
    """
    if isinstance(record, PairRecord):
        if record.matches is None:
            raise ValueError(f"pair ({record.image1}, {record.image2}) has no 'matches' file")
        path = Path(record.matches)
    else:
        path = Path(record)
    if not path.is_file():
        raise FileNotFoundError(f"matches file not found: {path}")
    with path.open("rb") as f:
        magic = f.read(4)
    if magic not in (b"PK\x03\x04", b"PK\x05\x06"):  # an .npz is a zip archive
        raise ValueError(f"{path}: not an .npz file (a zip archive of .npy arrays); it starts with {magic!r}")
    def damaged(e: BaseException) -> ValueError:  # a truncated zip, a CRC error, a bad .npy header
        return ValueError(f"{path}: cannot read as .npz, the file is damaged: {type(e).__name__}: {e}")

    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:
        raise damaged(e) from None
    arrays = {}
    with z:
        for k in z.files:
            try:
                arrays[k] = np.array(z[k])
            except ValueError as e:
                if "allow_pickle" not in str(e):
                    raise damaged(e) from None
                raise ValueError(f"{path}: array {k!r} holds Python objects (pickled data), which are never "
                                 "loaded; expected plain numeric arrays") from None
            except Exception as e:
                raise damaged(e) from None
    missing = [k for k in ("points1", "points2") if k not in arrays]
    if missing:
        raise ValueError(f"{path}: missing array(s) {missing}; found {sorted(arrays)}")
    _check_points(arrays, "points1", "points2", str(path))
    if "depth1" in arrays and arrays["depth1"].shape != (arrays["points1"].shape[0],):
        raise ValueError(
            f"{path}: 'depth1': expected shape ({arrays['points1'].shape[0]},), got {arrays['depth1'].shape}"
        )
    query_keys = [k for k in ("query1", "query2", "query_visible") if k in arrays]
    if query_keys:
        if len(query_keys) != 3:
            raise ValueError(f"{path}: expected all of query1, query2, query_visible, found only {query_keys}")
        _check_points(arrays, "query1", "query2", str(path))
        q = arrays["query1"].shape[0]
        if arrays["query_visible"].shape != (q,):
            raise ValueError(f"{path}: 'query_visible': expected shape ({q},), got {arrays['query_visible'].shape}")
    return arrays
