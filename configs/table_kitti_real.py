"""The real KITTI table: the shipped models beside the classical rows on ``kitti_test.jsonl``.

    python eval.py --config configs/table_kitti_real.py --only_checkpoints --out runs/tables/kitti_test
    python scripts/by_kind.py runs/tables/kitti_test/results.json $FMAT_REALDATA/kitti_test.jsonl --exclude stereo

Native resolution only by default (``--config.eval.resolutions="('native','input')"`` adds the
model-input table, at about twice the time).

The rows are shipped models (``fmat_jax/pretrained``), so a fresh clone reproduces the table
without training. Inference settings were chosen on ``kitti_val.jsonl``
(``--config.eval.split=val``) before the test split was evaluated. The PriorF row is the mean
geometry of ``kitti_train.jsonl``. Test pairs carry ``kind`` (temporal, cross, stereo);
``scripts/by_kind.py`` splits the table by it (stereo pairs share one F: report them apart).
"""

from configs import base

# the learned refiner's inference settings, chosen on kitti_val.jsonl (docs/INFERENCE.md)
REFINER = {"subpix_refiner": "kitti_refiner", "subpix_min_score": 0.5, "subpix_min_matches": 16,
           "subpix_threshold_px": 1, "subpix_min_sv_ratio": 0.4}
# the matcher's coarse read-out as trained (the soft-argmax over all cells); kitti_fine's card reads the
# 3x3 cells around the peak instead (coarse_readout="peak", chosen on kitti_val.jsonl)
EXPECTATION = {"coarse_readout": "expectation"}


def get_config():
    c = base.get_config("e2e")
    base.use_real_manifests(c, "kitti")
    # the "input" resolution of the table (each row runs at its own model input)
    c.data.image_size = (256, 832)
    # shipped models by name; their cards' inference options (chosen on val) unless a row overrides them
    c.eval.checkpoints = (
        # the network alone: its own stride-8 keypoints and weighted 8-point head, then the card's
        # setting (stride-4 keypoint grid, consensus head)
        {"name": "e2e_kitti_real", "path": "kitti", "options": {"keypoint_stride": 0, "consensus_hypotheses": 0}},
        {"name": "e2e_kitti_real_kp4+cons", "path": "kitti"},
        # the same with the learned fine-matching stage (configs/e2e_kitti_real_fine.py)
        {"name": "e2e_kitti_real_fine_kp4+cons", "path": "kitti_fine", "options": EXPECTATION},
        # and its matches refined by the learned full-resolution refiner (configs/refiner/kitti_real.py)
        {"name": "e2e_kitti_real_fine_kp4+cons+refiner", "path": "kitti_fine", "options": {**REFINER, **EXPECTATION}},
        # both with the card's peak read-out of the coarse matches
        {"name": "e2e_kitti_real_fine_kp4+cons+peak", "path": "kitti_fine"},
        {"name": "e2e_kitti_real_fine_kp4+cons+peak+refiner", "path": "kitti_fine", "options": REFINER},
        # kitti_fine trained further with synthetic cross pairs (configs/e2e_kitti_real_cross.py), its
        # card's options (kitti_fine's) and the refiner
        {"name": "e2e_kitti_real_cross+peak+refiner", "path": "kitti_cross", "options": REFINER},
        {"name": "sift_pointcn_kitti_real", "path": "kitti_sift_pointcn", "options": {"consensus_hypotheses": 0}},
        {"name": "sift_pointcn_kitti_real+cons", "path": "kitti_sift_pointcn"},
        # trained on the synthetic world only: what real training adds
        {"name": "quickstart_synthetic_only", "path": "quickstart"},
    )
    # the test-time sub-pixel refinement row (classical ZNCC matching after the network, ~6 s a pair
    # here) is a second evaluation, configs/table_kitti_real_sub.py
    c.eval.resolutions = ("native",)
    c.eval.num_pictures = 3
    return c
