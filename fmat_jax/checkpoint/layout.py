"""The names a checkpoint uses on disk: folders of a store, items of a step, metadata keys.

See the package docstring (``fmat_jax.checkpoint``) for the layout they make up.
"""

from __future__ import annotations

PARAMS, REST, METADATA = "params", "rest", "metadata"  # the items of a step directory
LAST_DIR, BEST_DIR, RUN_SUBDIR = "last", "best", "checkpoints"
DAMAGED_DIR = "damaged"  # steps that could not be read back are moved here, never deleted
TMP_MARKER = ".orbax-checkpoint-tmp"  # in the name of a save that has not finished
STEP_MARKER = "_CHECKPOINT_METADATA"  # written by orbax in every finished step directory
CHECKSUMS, BEST_BY = "checksums", "best_by"
RESERVED_METADATA_KEYS = ("step", "metrics", CHECKSUMS, BEST_BY)
