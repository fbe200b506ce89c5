"""Training throughput (pairs/s) of every model at the configs' input size, on this machine.

    python benchmarks/bench_train.py [--steps 20] [--batch 8] [--models e2e_w8pt,e2e_fc,deepf,sift_pointcn]

Times jitted train steps (after compilation) on a fixed random batch with the shapes of the
real pipeline; data loading is not included (the pipeline caches decoded pairs in memory and
prefetches in a background thread). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from configs import base  # noqa: E402
from fmat_jax import train_lib  # noqa: E402
from fmat_jax.models import build_model  # noqa: E402

VARIANTS = {
    "e2e_w8pt": ("e2e", {"head": "w8pt"}, 512),
    "e2e_fc": ("e2e", {"head": "fc"}, 0),
    "deepf": ("deepf", {}, 0),
    "sift_pointcn": ("sift_pointcn", {}, 0),
}


def random_batch(config, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    H, W = config.data.image_size
    P, Q, M = config.data.num_points, max(config.data.num_query, 1), config.data.num_sift

    def pts(n):
        return (rng.uniform(0, 1, (batch, n, 2)) * np.array([W - 1, H - 1])).astype(np.float32)

    F = np.tile(np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32), (batch, 1, 1))
    b = {
        "image1": rng.uniform(0, 1, (batch, H, W)).astype(np.float32),
        "image2": rng.uniform(0, 1, (batch, H, W)).astype(np.float32),
        "F": F,
        "points1": pts(P), "points2": pts(P), "points_mask": np.ones((batch, P), np.float32),
        "query1": pts(Q), "query2": pts(Q), "query_visible": np.ones((batch, Q), np.float32),
        "query_mask": np.ones((batch, Q), np.float32),
        "sift1": pts(M), "sift2": pts(M), "sift_mask": np.ones((batch, M), np.float32),
    }
    if config.data.num_query == 0:
        for k in ("query1", "query2", "query_visible", "query_mask"):
            b[k] = b[k][:, :0]
    return b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--models", default=",".join(VARIANTS))
    args = ap.parse_args()
    rows = []
    for name in args.models.split(","):
        if name not in VARIANTS:
            raise SystemExit(f"--models: unknown {name!r}; expected among {sorted(VARIANTS)}")
        model_name, overrides, num_query = VARIANTS[name]
        c = base.get_config(model_name)
        c.model.update(overrides)
        c.data.num_query = num_query
        c.loss.match_ce = c.loss.inlier_bce = 1.0 if model_name != "deepf" else 0.0
        c.loss.geometric = 0.1
        model = build_model(c.model)
        tx = train_lib.make_optimizer(c.optim, 1000)
        state = train_lib.create_train_state(c, model, tx)
        n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state["params"]))
        step = jax.jit(train_lib.make_train_step(model, tx, c), donate_argnums=0)
        batch = jax.device_put(random_batch(c, args.batch, np.random.default_rng(0)))
        t0 = time.perf_counter()
        state, terms = step(state, batch)
        jax.block_until_ready(terms["loss"])
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.steps):
            state, terms = step(state, batch)
        jax.block_until_ready(terms["loss"])
        dt = (time.perf_counter() - t0) / args.steps
        rows.append((name, n_params, compile_s, dt * 1e3, args.batch / dt))
        print(f"{name}: {args.batch / dt:.1f} pairs/s", file=sys.stderr)
    H, W = base.get_config().data.image_size
    print(f"\nTraining throughput, batch {args.batch}, input {H}x{W}, {jax.devices()[0].platform} "
          f"({len(jax.devices())} device(s)), {args.steps} timed steps after compilation\n")
    print("| model | params | compile s | ms/step | pairs/s |")
    print("|---|---:|---:|---:|---:|")
    for name, n, cs, ms, pps in rows:
        print(f"| {name} | {n:,} | {cs:.1f} | {ms:.0f} | {pps:.1f} |")


if __name__ == "__main__":
    main()
