"""The real KITTI table's refinement row: the shipped KITTI model plus test-time sub-pixel refinement.

    python eval.py --config configs/table_kitti_real_sub.py --only_checkpoints --out runs/tables/kitti_test_sub
    python scripts/by_kind.py runs/tables/kitti_test_sub/results.json $FMAT_REALDATA/kitti_test.jsonl --exclude stereo

Not a pure network row: every weighted match of the network is moved to the ZNCC peak of a 15x15
patch on the native images (``fmat_jax.subpixel``, the settings of docs/INFERENCE.md) and the
consensus head runs again on them. Beside it the two classical rows it is compared with. Its
settings were chosen on ``kitti_val.jsonl`` (M_ED median 0.121 px² against 0.884 without the
refinement and 0.126 for SIFT + MAGSAC++).
"""

from configs import table_kitti_real

SUBPIX = {"subpix_radius": 7, "subpix_search": 3, "subpix_min_score": 0.7, "subpix_min_matches": 16,
          "subpix_levels": -1, "subpix_threshold_px": 1, "subpix_min_sv_ratio": 0.4}


def get_config():
    c = table_kitti_real.get_config()
    c.eval.checkpoints = ({"name": "e2e_kitti_real_kp4+cons+sub", "path": "kitti", "options": SUBPIX},)
    c.eval.classical = ("sift_ransac", "sift_magsac")
    c.eval.net_magsac = False
    c.eval.throughput_batch = 1
    return c
