"""Table 1 on kitti_stereo: every row of the paper's table, trained and evaluated.

    python scripts/paper.py stereo
    python train.py --config=configs/paper/stereo.py:e2e_w8pt_ft2x   # one row by hand
"""

from configs.paper import common

TABLE = common.Table(
    name="stereo",
    preset={"data.preset": "kitti_stereo"},
    # rows and their training steps (batch 8): 800 steps = 8 epochs of 800 pairs
    steps={"e2e_w8pt": 800, "e2e_w8pt_ft2x": 300, "e2e_w8pt_ft2x_long": 400, "e2e_w8pt_ft3x": 250,
           "e2e": 800, "e2e_no_le": 800, "deepf": 800, "deepf_le": 800, "sift_pointcn": 800},
    finetune={
        # e2e_w8pt_ft2x trained further at 2x (a second cosine cycle, lower peak)
        "e2e_w8pt_ft2x_long": common.FineTune("e2e_w8pt_ft2x", 2, 2e-4),
    },
)


def get_config(row: str):
    """The training config of ``row`` (one of ``TABLE.steps``)."""
    return TABLE.get_config(row)
