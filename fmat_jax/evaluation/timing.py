"""Timing of the learned rows and what it depends on: the batched throughput's stack size
(:func:`throughput_batch_size`) and its measurement (:func:`time_batched`), the host
(:func:`machine_info`, :func:`cpu_model`) and the time an evaluation was written (:func:`utc_now`)."""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import jax
import numpy as np

from fmat_jax.predict import Predictor

__all__ = ["throughput_batch_size", "time_batched", "cpu_model", "machine_info", "utc_now"]


def throughput_batch_size(predictor: Predictor, available: int, max_batch: int, batch1_ms: float,
                          memory_mb: float, seconds: float, repeats: int = 3) -> int:
    """Pairs per stack for one learned row's batched timing: at most ``max_batch`` (and the
    ``available`` same-size pairs), at most ``memory_mb`` of its largest per-pair tensor
    (:meth:`Predictor.match_bytes_per_pair`: 32 pairs on a dense keypoint grid would need GiB of
    match logits), and a stack that its ``repeats + 1`` timed calls run through in about
    ``seconds`` at the row's batch-1 latency (rows with per-pair work after the network, such as the
    sub-pixel refinement, gain nothing from a large stack). ``memory_mb`` or ``seconds`` ≤ 0: no
    such cap. Never fewer than 1."""
    b = max(1, min(int(available), int(max_batch)))
    per_pair = predictor.match_bytes_per_pair()
    if memory_mb > 0 and per_pair > 0:
        b = min(b, max(1, int(memory_mb * 2 ** 20 // per_pair)))
    if seconds > 0 and np.isfinite(batch1_ms) and batch1_ms > 0:
        b = min(b, max(1, int(1e3 * seconds / ((repeats + 1) * batch1_ms))))
    return b


def time_batched(predictor: Predictor, imgs1: list, imgs2: list, repeats: int = 3) -> float:
    """Median ms per pair of ``predict_batch`` on one stack, after a warm-up (compilation) call."""
    predictor.predict_batch(imgs1, imgs2)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.predict_batch(imgs1, imgs2)
        times.append(1e3 * (time.perf_counter() - t0) / len(imgs1))
    return float(statistics.median(times))


def cpu_model() -> str:
    """The host CPU's model name (Linux ``/proc/cpuinfo``; else ``platform.processor()``, which may be
    empty): float32 training and timings differ between CPUs, so results record it."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor()


def machine_info() -> dict[str, Any]:
    """JAX version and backend, device count, CPU count and model: what the ms/pair columns depend on."""
    return {"jax": jax.__version__, "backend": jax.default_backend(), "devices": jax.device_count(),
            "cpu_count": os.cpu_count(), "cpu": cpu_model()}


def utc_now() -> str:
    """The current UTC time as ``YYYY-MM-DDTHH:MM:SSZ``."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
