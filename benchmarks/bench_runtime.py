"""Running time of the learned predictor (batch 1 and batched) against SIFT + RANSAC / MAGSAC++ / PoseLib.

Everything is timed in one run, on the same pairs, after a warm-up (the predictor's jit
compilation, OpenCV's first calls), as the median ms per pair:

* ``predictor batch 1``: ``Predictor.predict(img1, img2)`` end to end (gray conversion and
  ``cv2.INTER_AREA`` resize to the model input on the host, the jitted network, F mapped back to
  the original pixels);
* ``predictor forward only``: the jitted network alone on an already resized batch of 1;
* ``predictor batch B``: ``Predictor.predict_batch`` on B pairs, divided by B;
* the classical rows: :func:`fmat_jax.baselines.estimate` (SIFT detection + ratio-test matching +
  the robust estimator), per pair.

The pairs are synthetic KITTI-like stereo pairs (``fmat_jax.data.synthetic.render_pair``,
``kitti_stereo``, 1242x375 = W x H, i.e. KITTI's 375x1242 frames), resized with ``cv2.INTER_AREA``
for any other ``--sizes``. The predictor is a trained run (``--run``) or, without one, a freshly
initialized model of ``--config``: the running time does not depend on the weights.

Usage::

    python benchmarks/bench_runtime.py                                  # fresh quickstart model
    python benchmarks/bench_runtime.py --run runs/quickstart --sizes 1242x375,640x480 --out bench.json
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # configs/ is a top-level folder, not part of the package
    sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import jax  # noqa: E402

from fmat_jax import baselines  # noqa: E402
from fmat_jax.data.synthetic import render_pair  # noqa: E402
from fmat_jax.io import atomic_write_json  # noqa: E402
from fmat_jax.predict import Predictor, load_predictor, preprocess_image  # noqa: E402

RATIO_TARGET = 0.25  # predictor (batch 1) / SIFT+RANSAC


def _parse_sizes(text: str) -> list[tuple[int, int]]:
    sizes = []
    for item in text.split(","):
        try:
            w, h = (int(v) for v in item.lower().strip().split("x"))
        except ValueError:
            raise SystemExit(f"--sizes: expected WxH[,WxH...] (e.g. 1242x375), found {item!r}") from None
        if w < 8 or h < 8:
            raise SystemExit(f"--sizes: expected sizes of at least 8x8, found {item!r}")
        sizes.append((w, h))
    return sizes


def _load_config(path: Path):
    if not path.is_file():
        raise SystemExit(f"--config: {path} does not exist")
    spec = importlib.util.spec_from_file_location(f"_bench_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise SystemExit(f"--config: {path} has no get_config()")
    return module.get_config()


def _make_predictor(args) -> tuple[Predictor, str]:
    if args.run is not None:
        p = load_predictor(args.run)
        return p, f"trained run {args.run} (step {p.step})"
    from fmat_jax.models import build_model, init_params

    config = _load_config(args.config)
    model = build_model(config.model)
    params = init_params(model, jax.random.PRNGKey(0), tuple(config.data.image_size),
                         num_sift=int(config.data.num_sift))
    return Predictor(params, config), (f"freshly initialized model of {args.config} "
                                       "(timing does not depend on the weights)")


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(statistics.median(times))


def _time_size(predictor: Predictor, rendered: list[dict], w: int, h: int, methods: list[str], repeats: int,
               batch: int) -> list[dict]:
    """The rows of one image size ``w`` x ``h``: the predictor (batch 1, forward only, batched) and
    the classical ``methods``, each the median ms per pair over ``repeats`` passes."""
    rows = []
    pairs = []
    for r in rendered:
        a, b = r["image1"], r["image2"]
        if (a.shape[1], a.shape[0]) != (w, h):
            a = cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
            b = cv2.resize(b, (w, h), interpolation=cv2.INTER_AREA)
        pairs.append((a, b))

    def add(method, ms, **extra):
        rows.append({"method": method, "width": w, "height": h, "ms_per_pair": ms, **extra})
        print(f"  {method:28s} {w}x{h}: {ms:9.2f} ms/pair", flush=True)

    # batch 1, end to end
    predictor.predict(*pairs[0])
    add("predictor batch 1", _median_ms(lambda: [predictor.predict(a, b) for a, b in pairs], repeats)
        / len(pairs))
    # the network alone
    x1, S1 = preprocess_image(pairs[0][0], predictor.image_size)
    x2, S2 = preprocess_image(pairs[0][1], predictor.image_size)
    inputs = {"image1": x1[None], "image2": x2[None]}
    if predictor.name == "sift_pointcn":  # its SIFT inputs, computed once outside the timing
        inputs.update(predictor.sift_inputs([pairs[0][0]], [pairs[0][1]], [S1], [S2]))
    predictor.forward(inputs)
    add("predictor forward only", _median_ms(lambda: predictor.forward(inputs), repeats * len(pairs)))
    # batched
    B = int(batch)
    s1 = [pairs[i % len(pairs)][0] for i in range(B)]
    s2 = [pairs[i % len(pairs)][1] for i in range(B)]
    predictor.predict_batch(s1, s2)
    add(f"predictor batch {B}", _median_ms(lambda: predictor.predict_batch(s1, s2), repeats) / B, batch=B)
    for method in methods:
        baselines.estimate(method, *pairs[0])  # warm-up
        times, fails = [], 0
        for _ in range(repeats):
            for a, b in pairs:
                t0 = time.perf_counter()
                res = baselines.estimate(method, a, b)
                times.append(1e3 * (time.perf_counter() - t0))
                fails += int(not res.ok)
        add(method, float(statistics.median(times)), failures=fails, runs=len(times))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="trained run dir (default: a fresh model)")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "quickstart.py",
                    help="config of the fresh model when --run is not given")
    ap.add_argument("--sizes", default="1242x375", help="image sizes WxH, comma separated")
    ap.add_argument("--num_pairs", type=int, default=4, help="distinct rendered pairs (cycled)")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes over the pairs per row")
    ap.add_argument("--batch", type=int, default=32, help="batch of the batched predictor row")
    ap.add_argument("--methods", default="sift_ransac,sift_magsac,poselib", help="classical rows")
    ap.add_argument("--threads", type=int, default=-1, help="cv2.setNumThreads (-1: OpenCV's default)")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    if args.num_pairs < 1 or args.repeats < 1 or args.batch < 1:
        raise SystemExit("--num_pairs, --repeats and --batch must be >= 1")
    if args.threads >= 0:
        cv2.setNumThreads(args.threads)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in baselines.METHODS:
            raise SystemExit(f"--methods: unknown method {m!r}; expected among {list(baselines.METHODS)}")
    skipped = [m for m in methods if m not in baselines.available_methods()]
    methods = [m for m in methods if m not in skipped]

    predictor, origin = _make_predictor(args)
    device = jax.devices()[0]
    print(f"predictor: {predictor.name} at input {predictor.image_size[1]}x{predictor.image_size[0]} (WxH), {origin}")
    host = platform.processor() or platform.machine()
    print(f"device: {device.platform} {getattr(device, 'device_kind', '')}; host: {host}, "
          f"{os.cpu_count()} CPUs, OpenCV threads {cv2.getNumThreads()}", flush=True)
    rendered = [render_pair("kitti_stereo", 0, i, "test", max_points=8, num_queries=8) for i in range(args.num_pairs)]

    rows = []
    for w, h in _parse_sizes(args.sizes):
        rows += _time_size(predictor, rendered, w, h, methods, args.repeats, args.batch)

    print()
    print("| method | size (WxH) | ms/pair (median) |")
    print("|---|---|---:|")
    for r in rows:
        print(f"| {r['method']} | {r['width']}x{r['height']} | {r['ms_per_pair']:.2f} |")
    ratios = []
    for w, h in _parse_sizes(args.sizes):
        by = {r["method"]: r["ms_per_pair"] for r in rows if (r["width"], r["height"]) == (w, h)}
        if "sift_ransac" in by:
            ratio = by["predictor batch 1"] / by["sift_ransac"]
            ratios.append({"width": w, "height": h, "ratio": ratio, "target": RATIO_TARGET,
                           "met": ratio <= RATIO_TARGET})
            print(f"\n{w}x{h}: predictor (batch 1) / SIFT+RANSAC = {ratio:.3f} (target <= {RATIO_TARGET}: "
                  f"{'met' if ratio <= RATIO_TARGET else 'NOT met'})")
    if skipped:
        print(f"skipped (optional dependency missing): {skipped}")
    print(f"predictor: {origin}")
    if args.out is not None:
        report = {"machine": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
                  "device": f"{device.platform} {getattr(device, 'device_kind', '')}", "cv2": cv2.__version__,
                  "cv2_threads": cv2.getNumThreads(), "jax": jax.__version__, "predictor": origin,
                  "model": predictor.name, "input_size_wh": [predictor.image_size[1], predictor.image_size[0]],
                  "pairs": "synthetic kitti_stereo (render_pair seed 0, test textures)", "num_pairs": args.num_pairs,
                  "repeats": args.repeats, "rows": rows, "ratios": ratios, "skipped": skipped}
        atomic_write_json(args.out, report, indent=2)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
