"""Tests for fmat_jax.viz: line clipping, epipolar pictures, recall and training curves."""

from __future__ import annotations

import json
import subprocess
import sys

import matplotlib.image
import numpy as np
import pytest

from _reference import fundamental_from_pose, maxabs
from fmat_jax import viz
from fmat_jax.viz import (
    draw_epipolar_pair,
    draw_method_grid,
    epipolar_segments,
    line_endpoints,
    plot_recall_curves,
    plot_training_curves,
    recall_curve,
)

W, H = 96, 64
# Pure x-translation (rectified stereo): x2ᵀ F x1 = y1 - y2, epipolar lines are the rows.
F_RECT = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _general_pair(n=30, seed=0):
    """A general F (rotation + translation) and n exact correspondences inside a W x H image."""
    rng = np.random.default_rng(seed)
    K = np.array([[80.0, 0, (W - 1) / 2], [0, 80.0, (H - 1) / 2], [0, 0, 1]])
    a = np.deg2rad(4.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([-0.3, 0.05, 0.1])
    p1 = rng.uniform([10, 10], [W - 10, H - 10], (n, 2))
    depth = rng.uniform(3.0, 8.0, n)
    X = np.c_[p1, np.ones(n)] @ np.linalg.inv(K).T * depth[:, None]
    x2 = (X @ R.T + t) @ K.T
    p2 = x2[:, :2] / x2[:, 2:]
    return maxabs(fundamental_from_pose(K, K, R, t)), p1, p2


def _on_border(p, w, h, tol=1e-9):
    x, y = p
    on_x = abs(x + 0.5) < tol or abs(x - (w - 0.5)) < tol
    on_y = abs(y + 0.5) < tol or abs(y - (h - 0.5)) < tol
    inside = -0.5 - tol <= x <= w - 0.5 + tol and -0.5 - tol <= y <= h - 0.5 + tol
    return (on_x or on_y) and inside


def _green(rgb):
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (g > 180) & (r < 100) & (b < 100)


def _red(rgb):
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (r > 200) & (g < 110) & (b < 110)


# ----------------------------------------------------------------------------- line_endpoints


class TestLineEndpoints:
    def test_horizontal_and_vertical(self):
        np.testing.assert_allclose(line_endpoints([0, 1, -10], W, H), [[-0.5, 10], [W - 0.5, 10]])
        seg = line_endpoints([2, 0, -10], W, H)  # x = 5
        np.testing.assert_allclose(sorted(seg.tolist()), [[5, -0.5], [5, H - 0.5]])

    def test_diagonal_through_corners(self):
        # the line through (-0.5, -0.5) and (W-0.5, H-0.5)
        p, q = np.array([-0.5, -0.5, 1]), np.array([W - 0.5, H - 0.5, 1])
        seg = line_endpoints(np.cross(p, q), W, H)
        np.testing.assert_allclose(sorted(seg.tolist()), [[-0.5, -0.5], [W - 0.5, H - 0.5]], atol=1e-9)

    @pytest.mark.parametrize("line", [[0, 1, 10], [1, 0, -(W + 5)], [0, 0, 1], [np.nan, 1, 0],
                                      [1, 1, 1.0], [0, 0, 0]])
    def test_misses_degenerate_or_corner_only(self, line):
        # [1, 1, 1]: x + y + 1 = 0 touches the image only at its corner (-0.5, -0.5)
        assert line_endpoints(line, W, H) is None

    def test_random_lines_through_the_image(self):
        rng = np.random.default_rng(0)
        for _ in range(300):
            inside = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5])
            ang = rng.uniform(0, np.pi)
            d = np.array([np.cos(ang), np.sin(ang)])
            line = np.cross(np.r_[inside, 1.0], np.r_[inside + d, 1.0]) * rng.uniform(0.1, 100)
            seg = line_endpoints(line, W, H)
            assert seg is not None
            for p in seg:
                assert abs(line @ np.r_[p, 1.0]) / np.hypot(line[0], line[1]) < 1e-9
                assert _on_border(p, W, H)
            # the point we drew the line through lies between the two endpoints
            v, u = seg[1] - seg[0], inside - seg[0]
            assert -1e-9 <= (u @ v) / (v @ v) <= 1 + 1e-9


def test_epipolar_segments_pass_through_the_corresponding_points():
    F, p1, p2 = _general_pair()
    segs2 = epipolar_segments(F, p1, W, H)  # lines in image 2 of image-1 points
    segs1 = epipolar_segments(F.T, p2, W, H)  # lines in image 1 of image-2 points
    for seg2, seg1, a, b in zip(segs2, segs1, p1, p2):
        assert seg2 is not None and seg1 is not None
        for seg, _, pt in ((seg2, a, b), (seg1, b, a)):
            line = np.cross(np.r_[seg[0], 1.0], np.r_[seg[1], 1.0])
            assert abs(line @ np.r_[pt, 1.0]) / np.hypot(line[0], line[1]) < 1e-6
    assert epipolar_segments(F, np.array([[np.nan, 1.0]]), W, H) == [None]
    assert epipolar_segments(F, np.zeros((0, 2)), W, H) == []


# ----------------------------------------------------------------------------- pair and grid


def _png_rgb(path):
    """The pixels of a PNG that viz wrote, as the uint8 RGB its functions return."""
    return np.round(matplotlib.image.imread(path)[..., :3] * 255).astype(np.uint8)


def test_draw_pair_writes_png_and_returns_rgb(tmp_path):
    F, p1, p2 = _general_pair()
    rng = np.random.default_rng(0)
    img1, img2 = rng.uniform(0, 1, (H, W)).astype(np.float32), (rng.uniform(0, 255, (H, W, 3))).astype(np.uint8)
    path = tmp_path / "sub" / "pair.png"
    rgb = draw_epipolar_pair(img1, img2, p1, p2, F * 1.01 + 1e-4, F, path=path, title="pair")
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
    assert path.is_file()
    # the file holds exactly the returned pixels (one drawing of the figure, no second render)
    np.testing.assert_array_equal(_png_rgb(path), rgb)
    assert [p.name for p in path.parent.iterdir()] == ["pair.png"]  # no temporary left behind


def test_lines_are_drawn_on_the_epipolar_rows():
    """With F_RECT a point at row y has the epipolar line y in the other image: find it in pixels."""
    black = np.zeros((H, W))
    y = 20.0
    rgb = draw_epipolar_pair(black, black, np.array([[30.0, y]]), np.array([[50.0, y]]), F_RECT,
                             max_lines=1)
    # The two black image areas: mostly-dark columns and rows (the legend's text is thin).
    dark = rgb.sum(axis=2) < 30
    cols = np.flatnonzero(dark.mean(axis=0) > 0.3)
    split = cols[np.argmax(np.diff(cols))] + 1  # the white gap between the images
    for lo, hi in ((cols[0], split), (split, cols[-1] + 1)):
        rows = np.flatnonzero(dark[:, lo:hi].mean(axis=1) > 0.5)
        top, bottom = rows[0], rows[-1] + 1
        green_rows = np.flatnonzero(_green(rgb[top:bottom, lo:hi]).any(axis=1))
        assert green_rows.size > 0
        expected = (y + 0.5) / H * (bottom - top)  # pixel centre y maps to (y + 0.5) / H of the height
        assert abs(np.median(green_rows) + 0.5 - expected) < 2.0, (np.median(green_rows), expected)
        assert green_rows.max() - green_rows.min() <= 4  # one horizontal line


def test_estimate_and_gt_colours_and_failed_estimate():
    F, p1, p2 = _general_pair()
    black = np.zeros((H, W), np.uint8)
    both = draw_epipolar_pair(black, black, p1, p2, F, F @ np.diag([1, 1.2, 1]))
    failed = draw_epipolar_pair(black, black, p1, p2, None, F)
    nan_f = draw_epipolar_pair(black, black, p1, p2, np.full((3, 3), np.nan), F)
    assert _green(both).sum() > _green(failed).sum() + 300  # failed: only the legend's green
    assert _red(both).sum() > 300 and _red(failed).sum() > 300
    np.testing.assert_array_equal(failed, nan_f)  # a NaN F is drawn as failed


def test_pair_is_robust_to_nan_and_empty_points():
    F, p1, p2 = _general_pair(5)
    p1[1] = np.nan
    img = np.full((H, W), np.nan)
    for a, b in ((p1, p2), (None, None), (np.zeros((0, 2)), np.zeros((0, 2)))):
        rgb = draw_epipolar_pair(img, img, a, b, F, None)
        assert rgb.shape[2] == 3


@pytest.mark.parametrize("kwargs, match", [
    (dict(pts2=np.zeros((4, 2))), "same number"),
    (dict(pts1=np.zeros((5, 3)), pts2=np.zeros((5, 3))), "pts1"),
    (dict(F_est=np.eye(2)), "F_est"),
    (dict(img1=np.zeros((H, W, 2))), "img1"),
    (dict(img2=np.zeros((0, W))), "img2"),
])
def test_pair_argument_errors(kwargs, match):
    F, p1, p2 = _general_pair(5)
    args = dict(img1=np.zeros((H, W)), img2=np.zeros((H, W)), pts1=p1, pts2=p2, F_est=F)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        draw_epipolar_pair(**args)


def test_method_grid(tmp_path):
    F, p1, p2 = _general_pair()
    img = np.zeros((H, W))
    one = draw_method_grid(img, img, p1, p2, {"a": F}, F, tmp_path / "one.png")
    three = draw_method_grid(img, img[:, : W // 2], p1, p2,
                             {"a": F, "failed": None, "nan": np.full((3, 3), np.nan)}, F,
                             tmp_path / "three.png", title="methods")
    assert one.shape[1] == three.shape[1] and three.shape[0] > 2 * one.shape[0]
    assert (tmp_path / "three.png").is_file() and (tmp_path / "one.png").is_file()
    with pytest.raises(ValueError, match="estimates"):
        draw_method_grid(img, img, p1, p2, {}, F, None)


# ----------------------------------------------------------------------------- recall curves


def test_recall_curve_counts_failures_as_misses():
    v = [0.001, 0.03, None, np.nan, np.inf, 0.2]
    np.testing.assert_allclose(recall_curve(v, [0.0, 0.01, 0.05, 1.0]), [0, 1 / 6, 2 / 6, 3 / 6])
    with pytest.raises(ValueError, match="nsgd"):
        recall_curve([], [0.05])


def test_curve_styles_differ_beyond_the_colour_cycle():
    styles = [viz.curve_style(i) for i in range(40)]
    assert len(set(styles)) == 40  # the 11th curve no longer repeats the 1st
    assert styles[0] == ("C0", "-") and styles[10] == ("C0", "--") and styles[39] == ("C9", "-.")


def test_plot_recall_curves(tmp_path):
    rng = np.random.default_rng(0)
    data = {"ok": rng.uniform(0, 0.08, 50), "with failures": [0.01, None, np.nan, 0.3], "none": []}
    rgb = plot_recall_curves(data, tmp_path / "recall.png", max_threshold=0.1)
    assert rgb.ndim == 3 and (tmp_path / "recall.png").is_file()
    empty = plot_recall_curves({}, tmp_path / "empty.png")
    assert empty.ndim == 3 and (tmp_path / "empty.png").is_file()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="max_threshold"):
            plot_recall_curves(data, None, max_threshold=bad)


# ----------------------------------------------------------------------------- training curves


def _write_jsonl(path, records):
    path.write_text("".join((json.dumps(r) if not isinstance(r, str) else r) + "\n" for r in records))


def test_read_metrics_and_families(tmp_path):
    p = tmp_path / "metrics.jsonl"
    _write_jsonl(p, [
        {"step": 0, "loss": 10.0, "lr": 1e-3, "note": "start"},
        "",
        {"step": 10, "loss": None, "val/loss": 12.0, "val/M_ED": float("nan"), "flag": True},
        {"step": 20, "loss": float("inf"), "train/M_ED": 3.0},
        {"loss": 0.1},  # no step: its line position
    ])
    series = viz._read_metrics_jsonl(p)
    assert set(series) == {"loss", "lr", "val/loss", "val/M_ED", "train/M_ED"}
    xs, ys = series["loss"]
    assert xs == [0.0, 10.0, 20.0, 4.0]
    assert ys[0] == 10.0 and np.isnan(ys[1]) and np.isnan(ys[2]) and ys[3] == 0.1
    assert {viz._family(k) for k in series} == {"loss", "lr", "M_ED"}
    assert viz._family("model/grad_norm") == "model/grad_norm"


def test_plot_training_curves(tmp_path):
    p = tmp_path / "metrics.jsonl"
    recs = []
    for s in range(0, 200, 10):
        r = {"step": s, "loss": 10 * np.exp(-s / 30) + 1e-3, "lr": 1e-3}
        if s % 50 == 0:
            r.update({"val/loss": 11 * np.exp(-s / 30), "val/M_EA": None})
        recs.append(r)
    _write_jsonl(p, recs)
    rgb = plot_training_curves(p, tmp_path / "out" / "train.png")
    assert rgb.ndim == 3 and (tmp_path / "out" / "train.png").is_file()
    np.testing.assert_array_equal(_png_rgb(tmp_path / "out" / "train.png"), rgb)
    # three families (loss, lr, M_EA) on one row, below the title band: the picture is as tall as that
    assert rgb.shape[:2] == (round((3.2 + viz._CURVES_TITLE_IN) * viz._DPI), 3 * 5 * viz._DPI)
    # a file with no numeric metric, and an empty file: valid pictures
    q = tmp_path / "text.jsonl"
    _write_jsonl(q, [{"step": 1, "note": "x"}])
    assert plot_training_curves(q, None).ndim == 3
    (tmp_path / "empty.jsonl").write_text("")
    assert plot_training_curves(tmp_path / "empty.jsonl", None).ndim == 3


def test_training_curves_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.jsonl"):
        plot_training_curves(tmp_path / "missing.jsonl", None)
    bad = tmp_path / "bad.jsonl"
    _write_jsonl(bad, [{"step": 0, "loss": 1.0}, "{not json"])
    with pytest.raises(ValueError, match=r"bad.jsonl:2"):
        plot_training_curves(bad, None)
    arr = tmp_path / "arr.jsonl"
    _write_jsonl(arr, [[1, 2]])
    with pytest.raises(ValueError, match=r"arr.jsonl:1.*JSON object"):
        plot_training_curves(arr, None)
    step = tmp_path / "step.jsonl"
    _write_jsonl(step, [{"step": "ten", "loss": 1.0}])
    with pytest.raises(ValueError, match="step"):
        plot_training_curves(step, None)


def test_does_not_touch_the_users_backend_or_pyplot():
    code = (
        "import matplotlib, sys\n"
        "matplotlib.use('svg')\n"
        "from fmat_jax import viz\n"
        "viz.plot_recall_curves({'a': [0.01, 0.2]}, None)\n"
        "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_drawn_lines_pass_through_the_gt_points_in_each_image():
    """Reads the line data back from the axes: under F_gt each drawn line passes through a GT point
    of the image it is drawn in (catches a swapped F / Fᵀ or swapped images)."""
    from matplotlib.figure import Figure

    F, p1, p2 = _general_pair(6)
    img = np.zeros((H, W))
    fig = Figure()
    ax1, ax2 = fig.subplots(1, 2)
    viz._draw_pair_on_axes(ax1, ax2, img, img, p1, p2, None, F, max_lines=6)
    for ax, pts in ((ax1, p1), (ax2, p2)):
        assert len(ax.lines) == 6
        for ln, pt in zip(ax.lines, pts):
            xy = np.asarray(ln.get_xydata())
            line = np.cross(np.r_[xy[0], 1.0], np.r_[xy[-1], 1.0])
            assert abs(line @ np.r_[pt, 1.0]) / np.hypot(line[0], line[1]) < 1e-6
            assert ln.get_linestyle() == "--"
