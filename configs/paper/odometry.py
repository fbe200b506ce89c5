"""Table 1 on kitti_odometry (F varies pair to pair).

    python scripts/paper.py odometry
    python train.py --config=configs/paper/odometry.py:e2e_w8pt_ft3x   # one row by hand
"""

from configs.paper import common

TABLE = common.Table(
    name="odometry",
    preset={"data.preset": "kitti_odometry"},
    # rows and their training steps (batch 8); the weighted-8-point E2E gets more than 800 here,
    # where it is still improving at 800
    steps={"e2e_w8pt": 2800, "e2e_w8pt_ft2x": 300, "e2e_w8pt_ft3x": 150, "e2e_w8pt_ft3x_long": 250,
           "e2e_w8pt_ft3x_long2": 250, "e2e": 800, "deepf": 800, "sift_pointcn": 800},
    finetune={
        # e2e_w8pt_ft3x trained further at 3x (a second cosine cycle, lower peak)
        "e2e_w8pt_ft3x_long": common.FineTune("e2e_w8pt_ft3x", 3, 1.5e-4),
        # ... and a third cosine cycle at 3x (lower peak again)
        "e2e_w8pt_ft3x_long2": common.FineTune("e2e_w8pt_ft3x_long", 3, 1e-4),
    },
    test_time={"e2e_w8pt_ft3x_long2+cons": common.EvalOnly("e2e_w8pt_ft3x_long2", 1, common.CONSENSUS)},
)


def get_config(row: str):
    """The training config of ``row`` (one of ``TABLE.steps``)."""
    return TABLE.get_config(row)
