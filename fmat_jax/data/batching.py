"""Records → batches → devices: the deterministic, resumable, prefetching :class:`BatchIterator`
and :func:`shard_batch`.

A batch is the training example of :mod:`fmat_jax.data.examples` (``docs/ARCHITECTURE.md``, "A
training example") with a leading batch axis and a ``valid`` (B,) float32 key (0 for the
padding of a last, partial evaluation batch). Batch ``s`` is a pure function of ``(seed, s)``,
so a run resumed at step ``s`` sees exactly the batches of the uninterrupted run.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import queue
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fmat_jax.data.examples import (
    ExampleCache,
    check_image_size,
    finalize_example,
    photometric_jitter,
    prepare_pair,
    roll_camera2,
)
from fmat_jax.data.manifest import PairRecord

__all__ = ["ExampleOptions", "BatchIterator", "shard_batch"]


@dataclasses.dataclass(frozen=True)
class ExampleOptions:
    """How :class:`BatchIterator` builds each example of a batch (validated on construction).

    Attributes:
      image_size: ``(H, W)`` of the model input; num_points, num_query, sift_matches, num_sift:
        see :func:`~fmat_jax.data.examples.load_example`.
      require_same_size, sift_resolution: see :func:`~fmat_jax.data.examples.prepare_pair`.
      roll_deg: augmentation: camera 2 rolled about its optical axis by an angle drawn uniformly
        in ``±roll_deg`` (:func:`~fmat_jax.data.examples.roll_camera2`: F, points and pose follow
        exactly); 0 leaves examples unchanged.
      photometric: augmentation: :func:`~fmat_jax.data.examples.photometric_jitter` of this
        strength applied to each image independently; 0 = off.
      sparse_query_fraction: see :func:`~fmat_jax.data.examples.finalize_example`.
    """

    image_size: tuple[int, int]
    num_points: int
    num_query: int = 0
    sift_matches: bool = False
    num_sift: int = 0
    require_same_size: bool = False
    sift_resolution: str = "native"
    roll_deg: float = 0.0
    photometric: float = 0.0
    sparse_query_fraction: float = 0.5

    def __post_init__(self) -> None:
        roll_deg, photometric, fraction = self.roll_deg, self.photometric, self.sparse_query_fraction
        values = dict(image_size=check_image_size(self.image_size), num_points=int(self.num_points),
                      num_query=int(self.num_query), sift_matches=bool(self.sift_matches),
                      num_sift=int(self.num_sift), require_same_size=bool(self.require_same_size))
        if not (np.isfinite(roll_deg) and 0.0 <= float(roll_deg) <= 180.0):
            raise ValueError(f"roll_deg (data.augment_roll_deg): expected degrees in [0, 180], got {roll_deg}")
        if not (np.isfinite(photometric) and 0.0 <= float(photometric) <= 1.0):
            raise ValueError(f"photometric (data.augment_photometric): expected a strength in [0, 1], "
                             f"got {photometric}")
        if not (np.isfinite(fraction) and 0.0 <= float(fraction) <= 1.0):
            raise ValueError(f"sparse_query_fraction (data.sparse_query_fraction): expected a fraction in [0, 1], "
                             f"got {fraction}")
        values.update(roll_deg=float(roll_deg), photometric=float(photometric), sparse_query_fraction=float(fraction))
        for k, v in values.items():
            object.__setattr__(self, k, v)

    def cache_key(self, rec: PairRecord) -> tuple:
        """The key of ``rec``'s prepared pair in an :class:`~fmat_jax.data.examples.ExampleCache`:
        the pair and every option the prepared arrays depend on."""
        return (str(rec.image1), str(rec.image2), str(rec.matches), rec.F.tobytes(), self.image_size,
                self.sift_matches, self.sift_resolution)

    def prepare(self, rec: PairRecord) -> dict[str, Any]:
        """:func:`~fmat_jax.data.examples.prepare_pair` of ``rec`` with these options."""
        return prepare_pair(rec, self.image_size, sift_matches=self.sift_matches, sift_resolution=self.sift_resolution,
                            require_same_size=self.require_same_size)

    def example(self, prepared: Mapping[str, Any], seed: int, step: int, j: int, index: int,
                sample_points: bool) -> dict[str, np.ndarray]:
        """The example at position ``j`` of global batch ``step`` from the prepared pair ``index``.

        Subsampling of points and queries (with ``sample_points``) draws from
        ``default_rng([seed, step, j])``, the roll from ``default_rng([seed, step, j, 1])``, the
        photometric jitter of image 1 then image 2 from ``default_rng([seed, step, j, 2])``.
        """
        rng = np.random.default_rng([seed, int(step), int(j)]) if sample_points else None
        if self.roll_deg > 0:
            angle = np.random.default_rng([seed, int(step), int(j), 1]).uniform(-self.roll_deg, self.roll_deg)
            prepared = roll_camera2(prepared, angle)
        if self.photometric > 0:
            prng = np.random.default_rng([seed, int(step), int(j), 2])
            prepared = {**prepared, "image1": photometric_jitter(prepared["image1"], prng, self.photometric),
                        "image2": photometric_jitter(prepared["image2"], prng, self.photometric)}
        return finalize_example(prepared, self.num_points, self.num_query, self.num_sift, rng, int(index),
                                self.sparse_query_fraction)


class _Error:
    def __init__(self, exc: BaseException):
        self.exc = exc


_END = object()


class BatchIterator:
    """Deterministic, resumable, prefetching batches of training examples.

    Global step ``s`` lies in epoch ``e = s // steps_per_epoch``; the epoch's order is
    ``default_rng([seed, e]).permutation(n)`` (or ``arange(n)`` without shuffling) and batch
    ``s`` takes its ``s mod steps_per_epoch``-th slice of ``batch_size``. Point/query
    subsampling of position ``j`` of batch ``s`` uses ``default_rng([seed, s, j])``, its
    augmentations ``default_rng([seed, s, j, 1])`` (roll) and ``[seed, s, j, 2]`` (photometric,
    :meth:`ExampleOptions.example`). So every
    batch is a pure function of ``(seed, s)``: starting at ``start_step`` reproduces the
    uninterrupted sequence, and caching does not change any value.

    With ``process_count > 1`` each process yields rows
    ``[process_index·b, (process_index+1)·b)`` of every global batch, ``b = batch_size /
    process_count``.

    Without ``drop_remainder`` the last batch of an epoch is filled up with copies of its last
    pair and their ``valid`` is 0.

    Batches are produced by a background thread into a queue of depth ``prefetch``; an
    exception there is re-raised in the consumer. Use as an iterator and ``close()`` it (or a
    ``with`` block) when stopping early.

    Args:
      records: the split.
      batch_size: global batch size.
      image_size, num_points, num_query, sift_matches, num_sift, require_same_size, sift_resolution,
        roll_deg, photometric, sparse_query_fraction: the :class:`ExampleOptions` of every example
        (``self.options``); ``roll_deg`` and ``photometric`` are training augmentations.
      seed: shuffling / sampling seed.
      shuffle: reshuffle every epoch (training) or keep the split order (evaluation).
      drop_remainder: drop the last partial batch of each epoch.
      repeat: cycle through epochs forever (or up to ``num_steps``); else stop after epoch 0.
        Default: ``shuffle``.
      start_step: first global step to yield (resume).
      num_steps: stop before this global step (default: never with ``repeat``, else the end of
        the first epoch).
      sample_points: subsample GT points/queries at random (training) instead of the first P.
      prefetch: queue depth.
      process_index, process_count: multi-host slicing.
      cache_mb: LRU bound of the in-memory cache of decoded and resized pairs (0 disables).
      cache: an :class:`~fmat_jax.data.examples.ExampleCache` to use (and share) instead of a
        private one.
      num_workers: threads decoding the examples of one batch in parallel.
      name: split name used in messages.
    """

    def __init__(
        self,
        records: Sequence[PairRecord],
        *,
        batch_size: int,
        image_size: Sequence[int],
        num_points: int,
        num_query: int = 0,
        sift_matches: bool = False,
        num_sift: int = 0,
        seed: int = 0,
        shuffle: bool = True,
        drop_remainder: bool = True,
        repeat: bool | None = None,
        start_step: int = 0,
        num_steps: int | None = None,
        sample_points: bool | None = None,
        prefetch: int = 2,
        process_index: int = 0,
        process_count: int = 1,
        cache_mb: float = 1024.0,
        cache: ExampleCache | None = None,
        num_workers: int = 1,
        require_same_size: bool = False,
        sift_resolution: str = "native",
        roll_deg: float = 0.0,
        photometric: float = 0.0,
        sparse_query_fraction: float = 0.5,
        name: str = "split",
    ):
        self.records = list(records)
        self.name = name
        self._check_split(batch_size, drop_remainder, prefetch, process_index, process_count)
        self.options = ExampleOptions(
            image_size=image_size, num_points=num_points, num_query=num_query, sift_matches=sift_matches,
            num_sift=num_sift, require_same_size=require_same_size, sift_resolution=sift_resolution,
            roll_deg=roll_deg, photometric=photometric, sparse_query_fraction=sparse_query_fraction,
        )
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.drop_remainder = bool(drop_remainder)
        self.repeat = self.shuffle if repeat is None else bool(repeat)
        self.sample_points = self.shuffle if sample_points is None else bool(sample_points)
        self.start_step = int(start_step)
        n = len(self.records)
        self.steps_per_epoch = n // batch_size if drop_remainder else -(-n // batch_size)
        if num_steps is None:
            num_steps = None if self.repeat else self.steps_per_epoch
        self.num_steps = num_steps
        self.prefetch = int(prefetch)
        self.process_index = int(process_index)
        self.process_count = int(process_count)
        self.num_workers = max(1, int(num_workers))
        self.cache = cache if cache is not None else (ExampleCache(cache_mb) if cache_mb > 0 else None)
        self._perm_epoch: int | None = None
        self._perm: np.ndarray | None = None
        self._perm_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._stop = threading.Event()
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self.next_step = self.start_step
        self._closed = False

    def _check_split(self, batch_size: int, drop_remainder: bool, prefetch: int, process_index: int,
                     process_count: int) -> None:
        """ValueError unless the split, the batch size and the process slicing fit together."""
        name = self.name
        if not self.records:
            raise ValueError(f"BatchIterator: split '{name}' is empty (0 pairs); expected at least one")
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        if process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(f"process_index/process_count: expected 0 <= index < count, "
                             f"got {process_index}/{process_count}")
        if batch_size % process_count:
            raise ValueError(f"batch_size {batch_size} must be divisible by process_count {process_count}")
        if drop_remainder and len(self.records) < batch_size:
            raise ValueError(
                f"BatchIterator: split '{name}' has {len(self.records)} pairs, fewer than batch_size "
                f"{batch_size} with drop_remainder=True (no full batch)"
            )
        if prefetch < 1:
            raise ValueError(f"prefetch: expected >= 1, got {prefetch}")

    @property
    def roll_deg(self) -> float:
        """The roll augmentation of camera 2 (``options.roll_deg``; 0: off)."""
        return self.options.roll_deg


    # -- pure functions of the step ---------------------------------------------------------

    def _permutation(self, epoch: int) -> np.ndarray:
        with self._perm_lock:
            if self._perm_epoch != epoch:
                n = len(self.records)
                self._perm = np.random.default_rng([self.seed, epoch]).permutation(n) if self.shuffle else np.arange(n)
                self._perm_epoch = epoch
            return self._perm

    def global_indices(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """``(record indices (batch_size,), valid (batch_size,) bool)`` of global batch ``step``."""
        if step < 0:
            raise ValueError(f"step: expected >= 0, got {step}")
        epoch, pos = divmod(int(step), self.steps_per_epoch)
        perm = self._permutation(epoch)
        idx = perm[pos * self.batch_size : (pos + 1) * self.batch_size]
        valid = np.ones(self.batch_size, bool)
        if len(idx) < self.batch_size:
            valid[len(idx) :] = False
            idx = np.concatenate([idx, np.full(self.batch_size - len(idx), idx[-1])])
        return idx, valid

    def local_rows(self) -> slice:
        """Rows of the global batch that belong to this process."""
        b = self.batch_size // self.process_count
        return slice(self.process_index * b, (self.process_index + 1) * b)

    def _prepared(self, i: int) -> dict:
        rec = self.records[i]
        key = self.options.cache_key(rec) if self.cache is not None else None
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                return hit
        try:
            p = self.options.prepare(rec)
        except (ValueError, OSError) as e:
            raise type(e)(f"{e} [split '{self.name}', pair {i}: {rec.image1} | {rec.image2}]") from e
        if self.cache is not None:
            self.cache.put(key, p)
        return p

    def _example(self, step: int, j: int, i: int, valid: bool) -> dict[str, np.ndarray]:
        ex = self.options.example(self._prepared(int(i)), self.seed, step, j, int(i), self.sample_points)
        ex["valid"] = np.float32(1.0 if valid else 0.0)
        return ex

    def batch_at(self, step: int) -> dict[str, np.ndarray]:
        """This process's part of global batch ``step`` (synchronous; no thread)."""
        idx, valid = self.global_indices(step)
        rows = range(*self.local_rows().indices(self.batch_size))
        args = [(step, j, idx[j], valid[j]) for j in rows]
        if self.num_workers > 1:
            if self._pool is None:
                self._pool = concurrent.futures.ThreadPoolExecutor(self.num_workers, thread_name_prefix="fmat-load")
            examples = list(self._pool.map(lambda a: self._example(*a), args))
        else:
            examples = [self._example(*a) for a in args]
        return {k: np.stack([ex[k] for ex in examples]) for k in examples[0]}

    # -- background iteration ---------------------------------------------------------------

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _produce(self) -> None:
        step = self.start_step
        try:
            while self.num_steps is None or step < self.num_steps:
                if self._stop.is_set():
                    return
                batch = self.batch_at(step)
                if not self._put(batch):
                    return
                step += 1
        except BaseException as e:  # propagated to the consumer
            self._put(_Error(e))
            return
        self._put(_END)

    def __iter__(self) -> BatchIterator:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._closed:
            raise StopIteration
        if self._thread is None:
            self._queue = queue.Queue(maxsize=self.prefetch)
            self._thread = threading.Thread(target=self._produce, name=f"fmat-batches-{self.name}", daemon=True)
            self._thread.start()
        item = self._queue.get()
        if item is _END:
            self.close()
            raise StopIteration
        if isinstance(item, _Error):
            self.close()
            raise item.exc
        self.next_step += 1
        return item

    def __len__(self) -> int:
        if self.num_steps is None:
            raise TypeError("BatchIterator repeats forever (num_steps=None); it has no length")
        return max(0, self.num_steps - self.start_step)

    def close(self) -> None:
        """Stop the background thread and release it (idempotent)."""
        self._closed = True
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            while t.is_alive():
                try:  # unblock a producer waiting on a full queue
                    while True:
                        self._queue.get_nowait()
                except queue.Empty:
                    pass
                t.join(timeout=0.1)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> BatchIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def shard_batch(batch: Mapping[str, np.ndarray], sharding: Any) -> dict[str, Any]:
    """Put a NumPy batch on devices.

    Single process: ``jax.device_put(batch, sharding)``. Multi-process: each leaf is this
    process's slice of the global batch (as :class:`BatchIterator` yields it) and becomes a
    global ``jax.Array`` via ``jax.make_array_from_process_local_data``.

    Args:
      batch: dict of arrays with a leading batch axis.
      sharding: a ``jax.sharding.Sharding`` (or a pytree of them matching ``batch``).
    """
    import jax

    if jax.process_count() == 1:
        return jax.device_put(dict(batch), sharding)
    if isinstance(sharding, jax.sharding.Sharding):
        return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}
    return jax.tree.map(lambda s, v: jax.make_array_from_process_local_data(s, v), dict(sharding), dict(batch))
