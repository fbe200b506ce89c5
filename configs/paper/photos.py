"""Not a table of the paper: both 640x480 photo-like worlds mixed (half the pairs of every split from
walkaround, half from tum_indoor), for the real pairs (fountain + temple).

    python scripts/paper.py photos
"""

from configs.paper import common

TABLE = common.Table(
    name="photos",
    preset={"data.preset": "walkaround+tum_indoor", "data.image_size": (192, 256)},
    steps={"sift_pointcn": 800},
)


def get_config(row: str):
    """The training config of ``row`` (one of ``TABLE.steps``)."""
    return TABLE.get_config(row)
