"""Defaults shared by every config; the other files start from ``base.get_config()``.

Every field can be overridden on the command line, e.g.
``python train.py --config configs/quickstart.py --config.train.num_steps=100``;
a misspelt field is an error (the config is locked).

The ``model`` and ``loss`` sections are the package's own defaults, imported, not written out:
``fmat_jax.models.default_model_config(name)`` is a different field set for each model (which
``build_model`` also fills in for a field a config lacks, and checks for unknown ones), and
``fmat_jax.losses.LOSS_FIELDS`` is what ``batch_loss`` checks its fields against. A copy here would
be a second definition of the same defaults, kept equal only by a test; the import keeps one, in the
module that uses them. Configs import the package, never the reverse.
"""

from __future__ import annotations

import os

import ml_collections

from fmat_jax.evaluation.settings import EVAL_DEFAULTS
from fmat_jax.losses import LOSS_FIELDS
from fmat_jax.models import default_model_config


# one field per line, each with its comment (flax's config convention): long by design
def get_config(model: str = "e2e") -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    # seed of parameter init, data order and dropout-free training noise
    c.seed = 0

    d = c.data = ml_collections.ConfigDict()
    # "synthetic" (embedded default) | "manifest" | "kitti_raw" | "fmbench"
    d.source = "synthetic"
    # synthetic preset: kitti_stereo | kitti_odometry | tum_indoor | walkaround (| tum_indoor_rich |
    # walkaround_rich: photograph-like textures), or a mix "a+b"
    # (half the pairs of every split from each, interleaved)
    d.preset = "kitti_stereo"
    # seed of the rendered world (train/val/test use distinct derived seeds and textures)
    d.seed = 0
    # pairs per split (the paper's 1600/200/200)
    d.num_train = 1600
    d.num_val = 200
    d.num_test = 200
    # synthetic render scale relative to the preset's native size (1.0 = 1242x375 for KITTI)
    d.image_scale = 1.0
    # where rendered sets and GT-match caches live
    d.cache_dir = "data_cache"
    # processes rendering the synthetic set (once; cached)
    d.render_workers = 2
    # model input (H, W): images are resized to this, F/K/points rescaled consistently
    d.image_size = (128, 416)
    # GT inlier correspondences per pair (the paper's N = 40 for metrics and l_e)
    d.num_points = 40
    # dense matcher targets per pair for training (synthetic data only; 0 = grid keypoints)
    d.num_query = 0
    # also load SIFT ratio-test matches (the SIFT+PointCN model's input)
    d.sift_matches = False
    d.num_sift = 512
    # training augmentation: camera 2 rolled about its optical axis by a uniform angle in
    # +-augment_roll_deg degrees (an exact new pair: F, GT points and pose follow; 0 = off)
    d.augment_roll_deg = 0.0
    # training augmentation: photometric jitter of each image (gamma, contrast, brightness, blur,
    # sensor noise; examples.photometric_jitter) at this strength in [0, 1] (0 = off)
    d.augment_photometric = 0.0
    # real training pairs (manifest, kitti_raw, fmbench): num_query sparse matcher targets from
    # SIFT matches verified under F_gt (squared symmetric epipolar distance < query_threshold px²),
    # at most sparse_query_fraction of the queries; the rest are uniform points of image 1 whose
    # inlier label comes from F_gt
    d.query_threshold = 1.0
    d.sparse_query_fraction = 0.5
    # keep decoded, resized examples in memory (MB)
    d.memory_cache_mb = 2048
    # manifest source: paths of pairs.jsonl per split ("" = empty split; several joined by "+")
    d.manifest_train = ""
    d.manifest_val = ""
    d.manifest_test = ""
    # manifest source: mix_fraction of the training pairs from this synthetic preset ("" = none)
    d.mix_preset = ""
    d.mix_fraction = 0.25
    # kitti_raw / fmbench sources (see fmat_jax/data/sources.py)
    d.root = ""
    d.date = ""
    d.drives = ()
    d.mode = "stereo"
    d.step = 1
    d.dataset = ""
    d.split_fractions = (0.8, 0.1, 0.1)
    # kitti_odometry / tum_rgbd sources (also use root, mode, step, split_fractions; see sources.py):
    # sequences (KITTI "07", TUM folder names) each cut in time at split_fractions
    d.sequences = ()
    # ... or whole sequences per split (instead of data.sequences)
    d.sequences_train = ()
    d.sequences_val = ()
    d.sequences_test = ()
    # frames within this many seconds after a time cut of data.sequences belong to no split
    d.split_margin_s = 0.0
    # frame gaps k -> k+gap of temporal / cross pairs (() = (data.step,))
    d.frame_gaps = ()
    # camera of temporal pairs and (left, right) cameras of stereo / cross pairs (also kitti_raw)
    d.cam = 0
    d.cams = (0, 1)
    # pairs kept: min_baseline <= |t| <= max_baseline (m), rotation within [min, max] deg (max 0 = no limit)
    d.min_baseline = 0.015
    d.max_baseline = 0.0
    d.min_rotation_deg = 0.0
    d.max_rotation_deg = 0.0
    # tum_rgbd camera: "freiburg1" | "freiburg2" | "freiburg3" ("" = from the folder name)
    d.camera = ""
    # tum_rgbd: images between GT samples further apart than this (s), or outside the GT, are dropped
    d.max_gt_gap_s = 0.05
    # GT matches for real data: squared symmetric epipolar threshold (px^2) and count
    d.gt_threshold = 0.1
    d.gt_num = 40
    # threads computing those GT matches (SIFT) on first use; cached afterwards
    d.gt_workers = 1

    c.model = default_model_config(model)

    c.loss = ml_collections.ConfigDict(dict(LOSS_FIELDS))

    o = c.optim = ml_collections.ConfigDict()
    # adamw with linear warmup then cosine decay, global-norm gradient clipping
    o.learning_rate = 1e-3
    o.weight_decay = 1e-4
    o.warmup_steps = 100
    o.end_lr_fraction = 0.05
    o.clip_norm = 1.0

    t = c.train = ml_collections.ConfigDict()
    # global batch (split over jax.devices() and processes)
    t.batch_size = 8
    t.num_steps = 2000
    t.log_every = 25
    # validation (M_ED, M_EA, NSGD on the first num_val_pairs val pairs) and checkpoint cadence
    t.eval_every = 250
    t.num_val_pairs = 64
    t.checkpoint_every = 250
    t.keep_checkpoints = 3
    # best checkpoint by this validation metric, one of train_lib.validation_metric_names() (lower
    # is better, except val/recall@* and val/EA_coverage_*: higher); all train counts and cadences
    # are >= 1, checked with the model before anything is written (train_lib.check_config)
    t.best_metric = "val/M_ED_median"
    # start from the parameters of another run or a shipped model's name (fine-tuning, e.g. at a larger
    # data.image_size); used only when the workdir has no checkpoint yet ("" = random init from seed)
    t.init_from = ""
    # top-level parameter modules that train (e.g. ("fc_head",): the fc head on a frozen matcher and
    # PointCN); the others get no gradient, no update and no weight decay. () = all. With init_from,
    # these may be missing from that run (they start from their initialization)
    t.trainable = ()
    # top-level parameter modules that start from their initialization although init_from is set and
    # all modules train (new parts of the model, e.g. ("fine", "fine_log_inv_temp"): the fine stage)
    t.init_new = ()
    # multi-host: call jax.distributed.initialize() (auto-detected on Cloud TPU, SLURM, Open MPI;
    # elsewhere set JAX_COORDINATOR_ADDRESS=host:port and the two fields below on every host)
    t.distributed = False
    # number of processes and this process's id (0 / -1: let jax.distributed detect them)
    t.num_processes = 0
    t.process_id = -1
    # show a progress bar
    t.progress = True

    # every eval field with its default and a comment on it: fmat_jax/evaluation/settings.py
    c.eval = ml_collections.ConfigDict(dict(EVAL_DEFAULTS))
    return c


# where the real KITTI / TUM / photo manifests live, relative to the repository root (the
# FMAT_REALDATA environment variable, or the data.manifest_* fields themselves, point elsewhere)
REALDATA = os.environ.get("FMAT_REALDATA", "../shared/realdata")


def use_real_manifests(c: ml_collections.ConfigDict, name: str) -> ml_collections.ConfigDict:
    """Point ``c.data`` at ``<REALDATA>/<name>_{train,val,test}.jsonl``, keeping every pair of them."""
    c.data.source = "manifest"
    c.data.manifest_train = f"{REALDATA}/{name}_train.jsonl"
    c.data.manifest_val = f"{REALDATA}/{name}_val.jsonl"
    c.data.manifest_test = f"{REALDATA}/{name}_test.jsonl"
    # real sources keep at most num_<split> pairs: keep them all
    c.data.num_train, c.data.num_val, c.data.num_test = 100_000, 100_000, 100_000
    c.data.gt_workers = 2
    return c


def train_further(c: ml_collections.ConfigDict, init_from: str, num_steps: int) -> ml_collections.ConfigDict:
    """Every module of a trained model (``init_from``) trained further: ``train.trainable`` empty, AdamW
    1e-4 with 10 warm-up steps, evaluated and checkpointed every 50 steps, ``num_steps`` in all."""
    c.train.init_from = init_from
    c.train.trainable = ()
    c.train.num_steps = num_steps
    c.train.eval_every = 50
    c.train.checkpoint_every = 50
    c.optim.learning_rate = 1e-4
    c.optim.warmup_steps = 10
    return c


def add_fine_stage(c: ml_collections.ConfigDict, init_from: str, num_steps: int) -> ml_collections.ConfigDict:
    """Staged training of E2E's fine-matching stage on a trained model (``init_from``).

    The stage (``model.fine_window`` = 5, :mod:`fmat_jax.models.fine`) starts from its
    initialization and learns with PointCN on the frozen matcher (``train.trainable``: no backward
    pass through the encoder); its matches are supervised by every query's distance from the GT
    epipolar line (``loss.match_epipolar``) beside the data's matcher targets.
    """
    c.model.fine_window = 5
    c.loss.match_epipolar = 0.1
    c.train.init_from = init_from
    c.train.trainable = ("fine", "fine_log_inv_temp", "pointcn")
    c.train.num_steps = num_steps
    c.optim.learning_rate = 5e-4
    return c
