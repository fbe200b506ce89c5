"""The real TUM RGB-D table: the shipped models beside the classical rows on ``tum_test.jsonl``.

    python eval.py --config configs/table_tum_real.py --only_checkpoints --out runs/tables/tum_test

The rows are shipped models (``fmat_jax/pretrained``), so a fresh clone reproduces the table
without training. Inference settings were chosen on ``tum_val.jsonl`` (``--config.eval.split=val``,
11 pairs) before the test split was evaluated. The PriorF row is the mean geometry of
``tum_train.jsonl``.
"""

from configs import base

# the learned refiner's inference settings, chosen on tum_val.jsonl (docs/INFERENCE.md)
REFINER = {"subpix_refiner": "tum_refiner", "subpix_min_score": 0.5, "subpix_min_matches": 16,
           "subpix_threshold_px": 2, "subpix_min_sv_ratio": 0.4}


def get_config():
    c = base.get_config("e2e")
    base.use_real_manifests(c, "tum")
    # the "input" resolution of the table (each row runs at its own model input)
    c.data.image_size = (240, 320)
    # shipped models by name; their cards' inference options (chosen on val) unless a row overrides them
    c.eval.checkpoints = (
        {"name": "e2e_tum_real", "path": "tum", "options": {"keypoint_stride": 0, "consensus_hypotheses": 0}},
        {"name": "e2e_tum_real_kp4+cons", "path": "tum"},
        {"name": "e2e_tum_real_fine_kp4+cons", "path": "tum_fine"},
        # its matches refined by the learned full-resolution refiner (configs/refiner/tum_real.py)
        {"name": "e2e_tum_real_fine_kp4+cons+refiner", "path": "tum_fine", "options": REFINER},
        # and searched over rotations of image 2 (roll_search_deg; chosen on tum_val, docs/INFERENCE.md)
        {"name": "e2e_tum_real_fine_kp4+cons+refiner+roll", "path": "tum_fine",
         "options": {**REFINER, "roll_search_deg": 20}},
        {"name": "kitti_sift_pointcn", "path": "kitti_sift_pointcn"},
        {"name": "quickstart_synthetic_only", "path": "quickstart"},
    )
    c.eval.num_pictures = 3
    return c
