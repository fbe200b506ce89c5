"""Not a table of the paper: walkaround, a photographer walking around an object (the photo-collection
case of the real pairs, 640x480), the synthetic world closest to the real photograph pairs.

    python scripts/paper.py walkaround
"""

from configs.paper import common

TABLE = common.Table(
    name="walkaround",
    preset={"data.preset": "walkaround", "data.image_size": (192, 256)},
    steps={"e2e_w8pt": 1600, "sift_pointcn": 800},
)


def get_config(row: str):
    """The training config of ``row`` (one of ``TABLE.steps``)."""
    return TABLE.get_config(row)
