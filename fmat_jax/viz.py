# Over 500 lines only through its docstrings: one cohesive set of off-screen drawings and their helpers.
"""Pictures: epipolar-line figures (the paper's qualitative figure), recall curves, training curves.

Everything renders off-screen with matplotlib's Agg canvas (``matplotlib.figure.Figure`` +
``FigureCanvasAgg``), never through ``pyplot``: importing this module does not change the backend
a user has chosen, and no figure is left registered in pyplot's global state.

Every drawing function returns the picture as an ``(H, W, 3)`` uint8 RGB array and, when ``path``
is given, also writes it as a PNG atomically (:func:`fmat_jax.io.atomic_write_bytes`), creating
the folder if needed.

Conventions (``docs/ARCHITECTURE.md``): ``x2ᵀ F x1 = 0``; the epipolar line of a point ``x1`` of
image 1 is ``l2 = F x1`` (drawn in image 2) and that of ``x2`` is ``l1 = Fᵀ x2`` (drawn in
image 1); pixel centres are integers, so an image of size ``(W, H)`` covers
``[-0.5, W - 0.5] × [-0.5, H - 0.5]``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from fmat_jax.io import atomic_write_bytes

__all__ = [
    "line_endpoints",
    "epipolar_segments",
    "draw_epipolar_pair",
    "draw_method_grid",
    "recall_curve",
    "plot_recall_curves",
    "plot_training_curves",
]

EST_COLOR = "#00e000"  # estimated F: solid green
GT_COLOR = "#ff2d2d"  # ground-truth F: dashed red
POINT_COLOR = "#ffd700"  # GT correspondences: yellow
RECALL_MARKS = (0.01, 0.02, 0.05)  # NSGD thresholds marked on recall curves (FM-Bench uses 0.05)
_SPLIT_PREFIXES = ("train", "val", "valid", "validation", "test", "eval")
_DPI = 100


# ----------------------------------------------------------------------------- pure helpers


def line_endpoints(line: Sequence[float] | np.ndarray, width: int, height: int) -> np.ndarray | None:
    """Clips the line ``a x + b y + c = 0`` to the image rectangle.

    The rectangle is ``[-0.5, width - 0.5] × [-0.5, height - 0.5]`` (pixel centres at integers).

    Args:
      line: ``(3,)`` homogeneous line ``(a, b, c)``.
      width, height: image size in pixels.
    Returns:
      ``(2, 2)`` float64 ``[[x0, y0], [x1, y1]]``, the two points where the line crosses the
      rectangle's border (farthest apart), or None when the line misses the image, only touches a
      corner, is not finite, or is the line at infinity (``a = b = 0``).
    """
    a, b, c = (float(v) for v in np.asarray(line, dtype=np.float64).reshape(3))
    if not all(math.isfinite(v) for v in (a, b, c)):
        return None
    norm = math.hypot(a, b)
    if norm <= 1e-300:
        return None
    a, b, c = a / norm, b / norm, c / norm  # now c is the signed distance of the origin
    x0, x1, y0, y1 = -0.5, width - 0.5, -0.5, height - 0.5
    tol = 1e-9 * max(width, height, 1.0)
    pts: list[tuple[float, float]] = []
    if abs(b) > 1e-12:
        for x in (x0, x1):
            y = -(a * x + c) / b
            if y0 - tol <= y <= y1 + tol:
                pts.append((x, min(max(y, y0), y1)))
    if abs(a) > 1e-12:
        for y in (y0, y1):
            x = -(b * y + c) / a
            if x0 - tol <= x <= x1 + tol:
                pts.append((min(max(x, x0), x1), y))
    if len(pts) < 2:
        return None
    best, best_d = None, -1.0
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            d = (pts[i][0] - pts[j][0]) ** 2 + (pts[i][1] - pts[j][1]) ** 2
            if d > best_d:
                best, best_d = (pts[i], pts[j]), d
    if best is None or best_d <= tol**2:
        return None  # touches a single corner
    return np.array(best, dtype=np.float64)


def epipolar_segments(F: np.ndarray, pts: np.ndarray, width: int, height: int) -> list[np.ndarray | None]:
    """Clipped epipolar lines ``l_i = F x_i`` in an image of size ``(width, height)``.

    Pass ``F`` for lines in image 2 of points of image 1, and ``F.T`` for lines in image 1 of
    points of image 2.

    Args:
      F: ``(3, 3)``.
      pts: ``(N, 2)`` points ``(x, y)`` of the other image.
      width, height: size of the image the lines are drawn in.
    Returns:
      N entries, each a ``(2, 2)`` segment (see ``line_endpoints``) or None (line outside the
      image, a non-finite point or F).
    """
    F = np.asarray(F, dtype=np.float64).reshape(3, 3)
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    lines = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ F.T
    return [line_endpoints(l, width, height) for l in lines]


# ----------------------------------------------------------------------------- internals


def _usable_F(F: Any, name: str) -> np.ndarray | None:
    """(3, 3) float64, or None when F is None or not finite (drawn as 'failed')."""
    if F is None:
        return None
    F = np.asarray(F, dtype=np.float64)
    if F.shape != (3, 3):
        raise ValueError(f"{name}: expected a (3, 3) matrix or None, found shape {F.shape}")
    if not np.all(np.isfinite(F)) or not np.any(F):
        return None
    return F


def _display_image(img: Any, name: str) -> np.ndarray:
    """(H, W) or (H, W, 3) float in [0, 1] for imshow; NaN shown black."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name}: expected an (H, W) or (H, W, 3) image, found shape {a.shape}")
    if a.dtype == np.uint8:
        out = a.astype(np.float32) / 255.0
    elif a.dtype == np.uint16:
        out = a.astype(np.float32) / 65535.0
    elif a.dtype == bool:
        out = a.astype(np.float32)
    else:
        out = np.nan_to_num(a.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
        top = float(out.max())
        if top > 1.0:  # a float image in 0..255 (or larger): rescale rather than saturate
            out = out / (255.0 if top <= 255.0 else top)
    return np.clip(out, 0.0, 1.0)


def _points(pts: Any, name: str) -> np.ndarray:
    if pts is None:
        return np.zeros((0, 2))
    p = np.asarray(pts, dtype=np.float64)
    if p.size == 0:
        return np.zeros((0, 2))
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name}: expected an (N, 2) array of (x, y) points, found shape {p.shape}")
    return p


def _select(pts1: np.ndarray, pts2: np.ndarray, max_lines: int) -> np.ndarray:
    """Indices of up to max_lines finite point pairs, spread evenly over the list (deterministic)."""
    valid = np.flatnonzero(np.all(np.isfinite(pts1), axis=1) & np.all(np.isfinite(pts2), axis=1))
    if max_lines <= 0 or valid.size == 0:
        return valid[:0]
    if valid.size <= max_lines:
        return valid
    return valid[np.unique(np.round(np.linspace(0, valid.size - 1, max_lines)).astype(int))]


def _draw_lines(ax, F: np.ndarray, pts: np.ndarray, size: tuple[int, int], color: str, style: str) -> int:
    n = 0
    for seg in epipolar_segments(F, pts, size[0], size[1]):
        if seg is not None:
            ax.plot(seg[:, 0], seg[:, 1], linestyle=style, color=color, linewidth=1.3, alpha=0.95)
            n += 1
    return n


def _draw_pair_on_axes(ax1, ax2, im1: np.ndarray, im2: np.ndarray, pts1: np.ndarray, pts2: np.ndarray,
                       F_est: np.ndarray | None, F_gt: np.ndarray | None, max_lines: int) -> None:
    size1 = (im1.shape[1], im1.shape[0])
    size2 = (im2.shape[1], im2.shape[0])
    for ax, im in ((ax1, im1), (ax2, im2)):
        if im.ndim == 2:
            ax.imshow(im, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
        else:
            ax.imshow(im, interpolation="nearest")
        ax.set_xlim(-0.5, im.shape[1] - 0.5)
        ax.set_ylim(im.shape[0] - 0.5, -0.5)
        ax.set_axis_off()
    sel = _select(pts1, pts2, max_lines)
    # Lines first, points on top. Lines in image 2 for points of image 1 (F x1), and in image 1
    # for points of image 2 (Fᵀ x2).
    if F_gt is not None:
        _draw_lines(ax2, F_gt, pts1[sel], size2, GT_COLOR, "--")
        _draw_lines(ax1, F_gt.T, pts2[sel], size1, GT_COLOR, "--")
    if F_est is not None:
        _draw_lines(ax2, F_est, pts1[sel], size2, EST_COLOR, "-")
        _draw_lines(ax1, F_est.T, pts2[sel], size1, EST_COLOR, "-")
    else:
        for ax in (ax1, ax2):
            ax.text(0.5, 0.5, "failed", transform=ax.transAxes, ha="center", va="center",
                    color="red", fontsize=18, fontweight="bold",
                    bbox=dict(facecolor="white", alpha=0.7, edgecolor="red"))
    for ax, p in ((ax1, pts1), (ax2, pts2)):
        ok = np.all(np.isfinite(p), axis=1)
        ax.scatter(p[ok, 0], p[ok, 1], s=6, c=POINT_COLOR, linewidths=0)
        ax.scatter(p[sel, 0], p[sel, 1], s=28, c=POINT_COLOR, edgecolors="black", linewidths=0.8)


def _legend_handles(has_gt: bool) -> list[Line2D]:
    handles = [Line2D([], [], color=EST_COLOR, linestyle="-", label="estimate")]
    if has_gt:
        handles.append(Line2D([], [], color=GT_COLOR, linestyle="--", label="ground truth"))
    handles.append(Line2D([], [], color=POINT_COLOR, marker="o", linestyle="", markeredgecolor="black",
                          label="GT points"))
    return handles


def _render(fig: Figure, path: str | os.PathLike[str] | None) -> np.ndarray:
    """Draws the figure once on an Agg canvas; writes those pixels as a PNG (atomically) when path is
    given, so the file is the returned picture (``savefig`` would draw the figure a second time)."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    if path is not None:
        # zlib level 6: smaller files than matplotlib wrote (about 15% here), 0.2 s more for a 1500×2900 picture
        ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 6])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 3-channel array
            raise RuntimeError(f"could not encode the picture for {path} as PNG")
        atomic_write_bytes(path, png.tobytes())
    return rgb


def _pair_grid(im1: np.ndarray, im2: np.ndarray, rows: int, title: str,
               width_in: float = 12.0) -> tuple[Figure, list[tuple[Any, Any]]]:
    """A figure with ``rows`` pairs of image axes laid out in inches (aspect kept, no dead space).

    Each row: a 0.3 in caption strip, then image 1 and image 2 side by side at one common scale;
    a legend strip at the bottom and a title strip at the top when ``title`` is given.
    """
    margin, gap, caption, legend = 0.1, 0.12, 0.3, 0.35
    top = 0.45 if title else 0.05
    w1, h1 = im1.shape[1], im1.shape[0]
    w2, h2 = im2.shape[1], im2.shape[0]
    scale = (width_in - 2 * margin - gap) / (w1 + w2)  # inches per pixel
    row_h = scale * max(h1, h2)
    height_in = top + rows * (caption + row_h) + legend
    fig = Figure(figsize=(width_in, height_in), dpi=_DPI)
    pairs = []
    for r in range(rows):
        row_top = height_in - top - r * (caption + row_h) - caption  # top edge of the images
        boxes = ((margin, w1, h1), (margin + scale * w1 + gap, w2, h2))
        axes = []
        for left, w, h in boxes:
            rect = [left / width_in, (row_top - scale * h) / height_in, scale * w / width_in,
                    scale * h / height_in]
            axes.append(fig.add_axes(rect))
        pairs.append((axes[0], axes[1]))
    if title:
        fig.text(0.5, 1 - 0.22 / height_in, title, ha="center", va="center", fontsize=11)
    return fig, pairs


# ----------------------------------------------------------------------------- figures


def draw_epipolar_pair(
    img1: np.ndarray,
    img2: np.ndarray,
    pts1: np.ndarray | None,
    pts2: np.ndarray | None,
    F_est: np.ndarray | None,
    F_gt: np.ndarray | None = None,
    path: str | os.PathLike[str] | None = None,
    title: str = "",
    max_lines: int = 12,
) -> np.ndarray:
    """The paper's qualitative figure: both images side by side with epipolar lines.

    Up to ``max_lines`` GT correspondences (spread evenly over the list) get their epipolar
    lines: under ``F_est`` solid green, under ``F_gt`` dashed red; in image 2 the lines
    ``F x1`` of the image-1 points and in image 1 the lines ``Fᵀ x2`` of the image-2 points, clipped
    to the image. All finite GT points are drawn (yellow); the ones with lines are larger.

    Args:
      img1, img2: ``(H, W)`` or ``(H, W, 3)`` images (uint8, uint16 or float in [0, 1]); they may
        differ in size.
      pts1, pts2: ``(N, 2)`` GT correspondences in pixels of image 1 / image 2 (None or empty: no
        points, no lines); rows with NaN are skipped.
      F_est: ``(3, 3)`` estimate, or None / non-finite for a failed method (shown as "failed").
      F_gt: ``(3, 3)`` ground truth, or None to draw only the estimate.
      path: where to write the PNG (None: do not write).
      title: the figure title.
      max_lines: at most this many points get lines.
    Returns:
      ``(H_px, W_px, 3)`` uint8 RGB picture.
    """
    im1, im2 = _display_image(img1, "img1"), _display_image(img2, "img2")
    p1, p2 = _points(pts1, "pts1"), _points(pts2, "pts2")
    if len(p1) != len(p2):
        raise ValueError(f"pts1 and pts2: expected the same number of points, found {len(p1)} and {len(p2)}")
    Fe, Fg = _usable_F(F_est, "F_est"), _usable_F(F_gt, "F_gt")
    fig, pairs = _pair_grid(im1, im2, 1, title)
    ax1, ax2 = pairs[0]
    _draw_pair_on_axes(ax1, ax2, im1, im2, p1, p2, Fe, Fg, max_lines)
    ax1.set_title("image 1: lines Fᵀx2 of the image-2 points", fontsize=9)
    ax2.set_title("image 2: lines F x1 of the image-1 points", fontsize=9)
    fig.legend(handles=_legend_handles(Fg is not None), loc="lower center", ncol=3, fontsize=9,
               frameon=False)
    return _render(fig, path)


def draw_method_grid(
    img1: np.ndarray,
    img2: np.ndarray,
    pts1: np.ndarray | None,
    pts2: np.ndarray | None,
    estimates: Mapping[str, np.ndarray | None],
    F_gt: np.ndarray | None,
    path: str | os.PathLike[str] | None = None,
    title: str = "",
    max_lines: int = 8,
) -> np.ndarray:
    """One row per method (in dict order), each row drawn as ``draw_epipolar_pair`` draws a pair.

    Args:
      img1, img2, pts1, pts2, F_gt, max_lines: as for ``draw_epipolar_pair``.
      estimates: method name -> ``(3, 3)`` F, or None / non-finite when the method failed (its row
        says "failed").
      path: where to write the PNG (None: do not write).
      title: the figure title.
    Returns:
      ``(H_px, W_px, 3)`` uint8 RGB picture.
    Raises:
      ValueError: ``estimates`` is empty, or an argument has the wrong shape.
    """
    if not estimates:
        raise ValueError("estimates: expected at least one method name -> F, found an empty mapping")
    im1, im2 = _display_image(img1, "img1"), _display_image(img2, "img2")
    p1, p2 = _points(pts1, "pts1"), _points(pts2, "pts2")
    if len(p1) != len(p2):
        raise ValueError(f"pts1 and pts2: expected the same number of points, found {len(p1)} and {len(p2)}")
    Fg = _usable_F(F_gt, "F_gt")
    fig, pairs = _pair_grid(im1, im2, len(estimates), title)
    for (ax1, ax2), (name, F) in zip(pairs, estimates.items()):
        Fe = _usable_F(F, f"estimates[{name!r}]")
        _draw_pair_on_axes(ax1, ax2, im1, im2, p1, p2, Fe, Fg, max_lines)
        ax1.set_title(str(name) + ("" if Fe is not None else " (failed)"), loc="left", fontsize=10,
                      color="black" if Fe is not None else "red")
    fig.legend(handles=_legend_handles(Fg is not None), loc="lower center", ncol=3, fontsize=9,
               frameon=False)
    return _render(fig, path)


def _empty_figure(message: str, size: tuple[float, float] = (6.0, 3.0)) -> Figure:
    fig = Figure(figsize=size, dpi=_DPI)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_axis_off()
    ax.text(0.5, 0.5, message, ha="center", va="center", fontsize=11, transform=ax.transAxes, wrap=True)
    return fig


def _as_float_array(values: Any) -> np.ndarray:
    """1-D float64 array; None -> NaN."""
    if values is None:
        return np.zeros(0)
    if isinstance(values, np.ndarray):
        return values.astype(np.float64).ravel()
    return np.asarray(list(values) if not np.isscalar(values) else [values], dtype=np.float64).ravel()


def recall_curve(nsgd: Any, thresholds: Any) -> np.ndarray:
    """Fraction of pairs with NSGD < t for each threshold t; NaN / None / Inf count as misses.

    Args:
      nsgd: ``(P,)`` NSGD per pair (P >= 1).
      thresholds: ``(T,)``.
    Returns:
      ``(T,)`` float64 in [0, 1].
    """
    v = _as_float_array(nsgd)
    if v.size == 0:
        raise ValueError("nsgd: expected at least one pair, found none")
    v = np.where(np.isnan(v), np.inf, v)  # a failed pair never counts as recalled
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    return np.mean(v[None, :] < t[:, None], axis=1)


_LINESTYLES = ("-", "--", ":", "-.")


def curve_style(i: int) -> tuple[str, str]:
    """``(color, linestyle)`` of the ``i``-th curve of a plot: matplotlib's 10 default colours, then
    the same colours dashed, dotted and dash-dotted, so that up to 40 curves are told apart (an
    evaluation table has more rows than the colour cycle has colours)."""
    return f"C{i % 10}", _LINESTYLES[(i // 10) % len(_LINESTYLES)]


def plot_recall_curves(
    nsgd_by_method: Mapping[str, Any],
    path: str | os.PathLike[str] | None = None,
    max_threshold: float = 0.1,
    num: int = 201,
) -> np.ndarray:
    """Recall vs NSGD threshold (fraction of pairs with NSGD < t), one curve per method.

    A NaN / None NSGD (a failed pair) counts as a miss at every threshold: failures lower the
    curve instead of being dropped. The thresholds 0.01 / 0.02 / 0.05 are marked and each legend
    entry gives the recall at them (FM-Bench's %Recall is the value at 0.05).

    Args:
      nsgd_by_method: method name -> ``(P,)`` NSGD per pair (array, list, NaN/None allowed).
      path: where to write the PNG (None: do not write).
      max_threshold: the largest threshold on the x axis (> 0).
      num: number of thresholds evaluated in ``[0, max_threshold]``.
    Returns:
      ``(H_px, W_px, 3)`` uint8 RGB picture; an empty mapping gives a valid picture that says so.
    """
    if not (isinstance(max_threshold, (int, float)) and math.isfinite(max_threshold) and max_threshold > 0):
        raise ValueError(f"max_threshold: expected a finite number > 0, found {max_threshold!r}")
    if not nsgd_by_method:
        return _render(_empty_figure("recall curves: no methods given"), path)
    thresholds = np.linspace(0.0, float(max_threshold), max(int(num), 2))
    fig = Figure(figsize=(7.0, 4.5), dpi=_DPI)
    ax = fig.add_subplot(1, 1, 1)
    marks = [m for m in RECALL_MARKS if m <= max_threshold]
    for m in marks:
        ax.axvline(m, color="0.6", linestyle=":", linewidth=1.0)
        ax.text(m, 1.01, f"{m:g}", ha="center", va="bottom", fontsize=8, color="0.4",
                transform=ax.get_xaxis_transform())
    for i, (name, values) in enumerate(nsgd_by_method.items()):
        v = _as_float_array(values)
        color, linestyle = curve_style(i)
        if v.size == 0:
            ax.plot([], [], color=color, linestyle=linestyle, label=f"{name} (no pairs)")
            continue
        recall = recall_curve(v, thresholds)
        at = ", ".join(f"{r:.2f}" for r in recall_curve(v, marks))
        n_fail = int(np.sum(~np.isfinite(v)))
        label = f"{name} [{at}]" + (f" ({n_fail} failed)" if n_fail else "")
        ax.plot(thresholds, recall, linewidth=1.6, color=color, linestyle=linestyle, label=label)
    ax.set_xlim(0.0, float(max_threshold))
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("NSGD threshold")
    ax.set_ylabel("recall (fraction of pairs with NSGD < threshold)")
    marks_txt = "/".join(f"{m:g}" for m in marks)
    ax.legend(title=f"method [recall at {marks_txt}]" if marks else None, fontsize=8, title_fontsize=8,
              loc="lower right")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return _render(fig, path)


def _family(key: str) -> str:
    """'val/M_ED' and 'train/M_ED' and 'M_ED' -> 'M_ED': a split prefix is dropped."""
    parts = key.split("/")
    if len(parts) > 1 and parts[0].lower() in _SPLIT_PREFIXES:
        return "/".join(parts[1:])
    return key


def _read_metrics_jsonl(path: Path) -> dict[str, tuple[list[float], list[float]]]:
    """key -> (steps, values) for every numeric key (None / non-finite -> NaN)."""
    if not path.is_file():
        raise FileNotFoundError(f"metrics file not found: {path}")
    series: dict[str, tuple[list[float], list[float]]] = {}
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{lineno}: expected a JSON object per line, found invalid JSON ({e})") from e
            if not isinstance(rec, dict):
                raise ValueError(f"{path}:{lineno}: expected a JSON object, found {type(rec).__name__}")
            step = rec.get("step", lineno - 1)
            if isinstance(step, bool) or not isinstance(step, (int, float)):
                raise ValueError(f"{path}:{lineno}: field 'step': expected a number, found {step!r}")
            for key, value in rec.items():
                if key == "step" or isinstance(value, bool):
                    continue
                if value is None:
                    value = math.nan
                if not isinstance(value, (int, float)):
                    continue  # strings, lists: not a curve
                value = float(value) if math.isfinite(value) else math.nan
                xs, ys = series.setdefault(key, ([], []))
                xs.append(float(step))
                ys.append(value)
    return series


# the training curves' grid, in inches: the band of the figure's title, the margins round the grid,
# the gaps between cells (room for the tick labels, the x label and the next cell's title)
_CURVES_TITLE_IN = 0.3
_CURVES_MARGINS_IN = {"left": 0.75, "right": 0.2, "top": 0.35, "bottom": 0.5}
_CURVES_GAPS_IN = (0.85, 0.8)  # between columns, between rows


def _fixed_grid_layout(fig: Figure, nrows: int, ncols: int) -> None:
    """Places an ``nrows × ncols`` subplot grid with fixed margins and gaps in inches, below a band for
    the figure's title: ``tight_layout`` measures every tick label of every cell (most of the time
    of a run's 26-panel picture, redrawn at each of its validations) and ignores the title."""
    width, height = fig.get_figwidth(), fig.get_figheight()
    m = _CURVES_MARGINS_IN
    gap_w, gap_h = _CURVES_GAPS_IN
    cell_w = (width - m["left"] - m["right"] - (ncols - 1) * gap_w) / ncols
    cell_h = (height - _CURVES_TITLE_IN - m["top"] - m["bottom"] - (nrows - 1) * gap_h) / nrows
    fig.subplots_adjust(left=m["left"] / width, right=1.0 - m["right"] / width,
                        top=1.0 - (_CURVES_TITLE_IN + m["top"]) / height, bottom=m["bottom"] / height,
                        wspace=gap_w / cell_w, hspace=gap_h / cell_h)


def plot_training_curves(metrics_jsonl_path: str | os.PathLike[str],
                         path: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Training curves from a metrics JSON-lines file, one subplot per metric family.

    Each line is a JSON object with ``step`` (if missing: the line's position) and numeric metrics
    (e.g. ``loss``, ``lr``, ``val/M_ED``); non-numeric fields are ignored, None / NaN / Inf are
    gaps. A family is a key without its split prefix (``train/``, ``val/``, ``test/``, ``eval/``),
    so ``loss`` and ``val/loss`` share a subplot. A subplot uses a log y axis when all its finite
    values are positive and span more than two decades.

    Args:
      metrics_jsonl_path: the ``.jsonl`` file.
      path: where to write the PNG (None: do not write).
    Returns:
      ``(H_px, W_px, 3)`` uint8 RGB picture; a file with no numeric metric gives a valid picture
      that says so.
    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: a line is not a JSON object, or its ``step`` is not a number.
    """
    src = Path(metrics_jsonl_path)
    series = _read_metrics_jsonl(src)
    families: dict[str, list[str]] = {}
    for key in series:
        families.setdefault(_family(key), []).append(key)
    if not families:
        return _render(_empty_figure(f"no numeric metrics in {src.name}"), path)
    n = len(families)
    ncols = min(3, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(5.0 * ncols, 3.2 * nrows + _CURVES_TITLE_IN), dpi=_DPI)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    _fixed_grid_layout(fig, nrows, ncols)
    for ax in axes.ravel()[n:]:
        ax.set_axis_off()
    for ax, (fam, keys) in zip(axes.ravel(), families.items()):
        finite_all: list[np.ndarray] = []
        for key in keys:
            xs, ys = (np.asarray(a, dtype=np.float64) for a in series[key])
            order = np.argsort(xs, kind="stable")
            xs, ys = xs[order], ys[order]
            finite = ys[np.isfinite(ys)]
            finite_all.append(finite)
            label = key + (" (no finite values)" if finite.size == 0 else "")
            ax.plot(xs, ys, marker="o" if len(xs) <= 30 else None, markersize=3, linewidth=1.2, label=label)
        vals = np.concatenate(finite_all)
        if vals.size and np.all(vals > 0) and vals.max() / vals.min() > 100.0:
            ax.set_yscale("log")
        ax.set_title(fam, fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(True, alpha=0.3)
        if len(keys) > 1 or keys[0] != fam or vals.size == 0:
            ax.legend(fontsize=7)
    fig.suptitle(src.name, fontsize=10, y=1.0 - 0.12 / fig.get_figheight(), va="top")
    return _render(fig, path)
