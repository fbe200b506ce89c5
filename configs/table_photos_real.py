"""The real-photographs table: the shipped models on the 30 calibrated pairs of ``pairs.jsonl``.

    python eval.py --config configs/table_photos_real.py --only_checkpoints --out runs/tables/photos

Strecha fountain-P11 (19 pairs, 1536x1024) and Middlebury templeSR (11 pairs, 640x480): scenes
no training pair shows. The rows are shipped models (``fmat_jax/pretrained``), so a fresh clone
reproduces the table without training; each runs with its card's inference options. The PriorF
row is the mean geometry of the photo model's training pairs (``photos_train.jsonl`` and
``tum_train.jsonl``).
"""

from configs import base


def get_config():
    c = base.get_config("e2e")
    r = base.REALDATA
    base.use_real_manifests(c, "tum")
    c.data.manifest_train = f"{r}/photos_train.jsonl+{r}/tum_train.jsonl"
    c.data.manifest_test = f"{r}/pairs.jsonl"
    c.data.image_size = (240, 320)
    c.eval.checkpoints = (
        {"name": "e2e_photo_real_kp4+cons", "path": "photo"},
        {"name": "e2e_tum_real_kp4+cons", "path": "tum"},
        {"name": "kitti_sift_pointcn", "path": "kitti_sift_pointcn"},
        {"name": "quickstart_synthetic_only", "path": "quickstart"},
    )
    c.eval.resolutions = ("native",)
    c.eval.num_pictures = 3
    return c
