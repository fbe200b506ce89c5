"""What the tables of ``configs/paper/`` share: the data splits, the base rows, the fine-tune and
test-time recipes that several tables use, and :class:`Table`, which turns a table's rows into
``train.py`` overrides, ``eval.py`` checkpoint entries and configs.

A row's overrides are applied on top of its config file (``CONFIGS``); ``Table.get_config(row)``
returns that config, the one ``python train.py --config=<config file> --config.<key>=<value> ...``
(the command ``scripts/paper.py`` prints) trains.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import ml_collections

# the synthetic sets: 800 train / 100 val / 200 test pairs (test: the paper's 200)
DATA = {"data.num_train": 800, "data.num_val": 100, "data.num_test": 200}

# the rows trained from scratch and their config files (a fine-tune row uses its source's)
CONFIGS = {
    "e2e": "configs/e2e_kitti.py",
    "e2e_no_le": "configs/e2e_no_le.py",
    "e2e_w8pt": "configs/quickstart.py",
    "deepf": "configs/deepf.py",
    "deepf_le": "configs/deepf_le.py",
    "sift_pointcn": "configs/sift_pointcn.py",
}

# the paper's fc-head rows of every table are its literal recipe: the paper's reconstruction layer
# from its default start, trained end to end from a random initialization (configs/e2e_kitti.py's
# own default is the staged, column-pivoted recipe on kitti_stereo)
PAPER_LITERAL = {"model.fc_parametrization": "paper", "model.fc_init_F": (), "train.init_from": "",
                 "train.trainable": ()}
# and for the E2E rows the paper's flatten at the base learning rate and the F loss in pixels
# (configs/e2e_kitti.py adds the prior-residual input, which needs the prior F, at a tenth of it, and
# compares F in [-1, 1] coordinates)
PAPER_LITERAL_E2E = {"model.fc_input": "paper", "optim.learning_rate": 1e-3, "loss.f_frame": "pixels"}
# and the paper's l_e weight for the E2E row (configs/e2e_kitti.py weights it 10x; e2e_no_le keeps 0)
PAPER_LITERAL_LE = {"loss.epipolar": 0.001}
LITERAL_ROWS = ("e2e", "e2e_no_le", "deepf", "deepf_le")


@dataclasses.dataclass(frozen=True)
class FineTune:
    """A row that continues another row of the same table (``train.init_from``; the config is the
    source's) at ``factor`` times the table's input size, with peak learning rate ``lr`` and the
    ``extra`` overrides. Scaling the input only works for a size-free model (E2E-w8pt: the same
    parameters at any size)."""

    source: str
    factor: float
    lr: float
    extra: dict = dataclasses.field(default_factory=dict)


# every fine-tune has the F terms on from the first step (the matcher is trained already) and a
# short warmup
FINETUNE_FIXED = {"loss.f_loss_start": 0.0, "optim.warmup_steps": 20}

# the consensus F head (geometry.consensus_eight_point) on a w8pt run's own matches and weights;
# settings chosen on the tum_indoor *val* split with e2e_w8pt_long_ft2x: the lowest median M_ED of
# the 12-point grid of `python tools/consensus_sweep.py --run runs/paper/tum/e2e_w8pt_long_ft2x
# --preset tum_indoor --split val`
CONSENSUS = {"consensus_hypotheses": 512, "consensus_threshold_px": 2.0, "consensus_top": 8,
             "consensus_refine_iters": 8}

# the fine-tune rows of more than one table
FINETUNE = {
    # e2e_w8pt at twice its input size
    "e2e_w8pt_ft2x": FineTune("e2e_w8pt", 2, 3e-4),
    # e2e_w8pt_ft2x at three times the table's input size
    "e2e_w8pt_ft3x": FineTune("e2e_w8pt_ft2x", 3, 2e-4),
    # e2e_w8pt trained further at its own size (a second cosine cycle)
    "e2e_w8pt_long": FineTune("e2e_w8pt", 1, 5e-4),
    # e2e_w8pt_long at twice its input size
    "e2e_w8pt_long_ft2x": FineTune("e2e_w8pt_long", 2, 3e-4),
    # e2e_w8pt_long_ft2x trained further at 2x with the consensus head in the loop, 1024 hypotheses
    # (level with CONSENSUS's 512 in tools/consensus_sweep.py on the tum val split; the eval-only rows
    # use CONSENSUS)
    "e2e_w8pt_long_ft2x_cons": FineTune("e2e_w8pt_long_ft2x", 2, 2e-4, {
        "model.consensus_hypotheses": 1024, "model.consensus_threshold_px": 2.0, "model.consensus_top": 8,
        "model.consensus_refine_iters": 8}),
}

# test-time sub-pixel refinement of a run's matches on the native images (fmat_jax.subpixel: a 15x15
# ZNCC patch within +-3 px, two-stage parabola fit; weights gated by ZNCC > 0.7), then the consensus
# head again on the refined matches. Settings: the lowest median M_ED of a 9-point grid on the
# tum_indoor *val* split with e2e_w8pt_long_ft2x_cons (`python tools/subpix_sweep.py --run
# runs/paper/tum/e2e_w8pt_long_ft2x_cons --preset tum_indoor --split val`); with fewer than 16 gated matches
# the run's own estimate is kept (inference.SUBPIX_DEFAULTS)
SUBPIX = {"subpix_radius": 7, "subpix_search": 3, "subpix_min_score": 0.7, "subpix_min_matches": 16,
          "subpix_levels": -1}  # pyramid levels from the resize: 0 for tum at 384x512 or 480x640
# the same network on a keypoint grid of every 4th input pixel instead of its stride-8 cell centres
# (inference.KEYPOINT_DEFAULTS: four times the matches into PointCN and the F head, same parameters);
# stride 4 against the own grid on the tum val split (eval.py entries ?keypoint_stride=4: EA coverage
# 27% vs 20% alone)
KEYPOINTS = {"keypoint_stride": 4}


@dataclasses.dataclass(frozen=True)
class EvalOnly:
    """An eval-only row: the trained row ``source`` evaluated at ``factor`` times its table's input
    size and/or with other values of its parameter-free head fields ``head`` (no retraining)."""

    source: str
    factor: float = 1
    head: dict = dataclasses.field(default_factory=dict)


# the F head on the refined matches at 1 image pixel instead of the model's 2 px times the resize:
# the lowest median of a 5-point threshold sweep on the tum val split (subpix_sweep.py --settings
# 7:3:0.7:16:-1:<tau>)
_SUB_TAU1 = {**CONSENSUS, **SUBPIX, "subpix_threshold_px": 1.0}
# the eval-only rows of every table that has their source (test-time rows follow their run in the
# tables, in this order)
TEST_TIME = {
    "e2e_w8pt@2x": EvalOnly("e2e_w8pt", 2),
    # the consensus head on a run's own matches (sift_pointcn too: the SIFT + learned-outlier-rejection
    # baseline gets the same head, for a fair row)
    **{f"{row}+cons": EvalOnly(row, 1, CONSENSUS)
       for row in ("e2e_w8pt", "e2e_w8pt_long", "e2e_w8pt_long_ft2x", "e2e_w8pt_ft3x", "sift_pointcn")},
    "e2e_w8pt_long_ft2x_cons+sub": EvalOnly("e2e_w8pt_long_ft2x_cons", 1, {**CONSENSUS, **SUBPIX}),
    "e2e_w8pt_long_ft2x_cons+sub_tau1": EvalOnly("e2e_w8pt_long_ft2x_cons", 1, _SUB_TAU1),
    # ... and the fallback under 64 gated matches instead of 16: the lowest val mean of {16, 32, 64} at
    # that threshold, the median unchanged (--settings 7:3:0.7:<n>:-1:1); for near-flat pairs that pass
    # the gate with 17-22
    "e2e_w8pt_long_ft2x_cons+sub_tau1_n64": EvalOnly("e2e_w8pt_long_ft2x_cons", 1,
                                                     {**_SUB_TAU1, "subpix_min_matches": 64}),
    # ... and, instead, the fallback when the refined F is near rank 1 (geometry.singular_value_ratio
    # under 0.4): the lowest val M_ED mean over three consensus draws of {0.05, ..., 0.6} (tools/
    # degenerate_f.py --fallback; every true F of the TUM sets and the real pairs is above 0.78)
    "e2e_w8pt_long_ft2x_cons+sub_tau1_sv": EvalOnly("e2e_w8pt_long_ft2x_cons", 1,
                                                    {**_SUB_TAU1, "subpix_min_sv_ratio": 0.4}),
    # the stride-4 keypoint grid alone with the run's trained head, and with the refinement above
    "e2e_w8pt_long_ft2x_cons_kp4": EvalOnly("e2e_w8pt_long_ft2x_cons", 1, KEYPOINTS),
    "e2e_w8pt_long_ft2x_cons_kp4+sub_tau1_sv": EvalOnly("e2e_w8pt_long_ft2x_cons", 1,
                                                        {**_SUB_TAU1, "subpix_min_sv_ratio": 0.4, **KEYPOINTS}),
}


def cadence(steps: int) -> dict:
    """Validation and checkpoints four times per run, at a multiple of 100 steps (at least 100)."""
    every = max(100, steps // 4 // 100 * 100)
    return {"train.eval_every": every, "train.checkpoint_every": every}


def run_dir(table: str, row: str) -> Path:
    """The workdir of a table's row, relative to the repository root."""
    return Path("runs") / "paper" / table / row


def set_field(config: ml_collections.ConfigDict, key: str, value) -> None:
    """``config.<key> = value`` for a dotted ``key`` (a field missing from ``config`` is an error,
    as it is for ``--config.<key>=`` on the command line)."""
    *parents, name = key.split(".")
    node = config
    for part in parents:
        node = node[part]
    if name not in node:
        raise KeyError(f"override {key}: {name!r} is not a field of config.{'.'.join(parents)}")
    node[name] = value


@dataclasses.dataclass(frozen=True)
class Table:
    """One table of the paper's experiments: its synthetic world and its rows.

    ``preset``: the ``data.*`` overrides of the table's world (``data.image_size`` defaults to
    (128, 416)); ``steps``: every trained row (a key of ``CONFIGS``, ``FINETUNE`` or ``finetune``)
    with its training steps (batch 8), in training order; ``finetune`` / ``test_time``: the
    table's own fine-tune and eval-only rows, beside the shared ``FINETUNE`` / ``TEST_TIME``.
    """

    name: str
    preset: dict
    steps: dict
    finetune: dict = dataclasses.field(default_factory=dict)
    test_time: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        where = f"configs/paper/{self.name}.py"
        order = list(self.steps)
        for row in order:
            if row not in CONFIGS and row not in self.fine_tunes:
                raise ValueError(f"{where}: row {row!r} is neither a base row ({', '.join(CONFIGS)}) "
                                 "nor a fine-tune row")
            src = self.fine_tunes[row].source if row in self.fine_tunes else None
            if src is not None and (src not in self.steps or order.index(src) > order.index(row)):
                raise ValueError(f"{where}: fine-tune row {row!r} needs its source {src!r} listed before it")

    @property
    def fine_tunes(self) -> dict:
        return {**FINETUNE, **self.finetune}

    @property
    def test_time_rows(self) -> dict:
        return {**TEST_TIME, **self.test_time}

    def lineage(self, row: str) -> list[str]:
        """A row and the chain of fine-tune sources it starts from: ``[row, source, source's source, ...]``."""
        chain, fine_tunes = [row], self.fine_tunes
        while chain[-1] in fine_tunes:
            chain.append(fine_tunes[chain[-1]].source)
        return chain

    def config_of(self, row: str) -> str:
        """The config file of a row (a fine-tune row uses its source's, recursively)."""
        return CONFIGS[self.lineage(row)[-1]]

    def input_size(self, factor: float = 1) -> tuple[int, int]:
        """The table's model input ``(H, W)`` times ``factor`` (both sides must stay multiples of 8)."""
        h, w = self.preset.get("data.image_size", (128, 416))
        size = (round(h * factor), round(w * factor))
        if any(v % 8 or v != side * factor for v, side in zip(size, (h, w))):
            raise ValueError(f"input_size({self.name!r}, {factor}): {h}x{w} times {factor} "
                             "is not a whole multiple of 8")
        return size

    def data_overrides(self) -> dict:
        return {**self.preset, **DATA}

    def train_overrides(self, row: str) -> dict:
        """The ``--config.<key>=<value>`` overrides of a trained row, on top of ``config_of(row)``."""
        steps = self.steps[row]
        out = {**self.preset, **DATA, "train.num_steps": steps, **cadence(steps), "train.progress": False}
        if row in LITERAL_ROWS:
            out.update(PAPER_LITERAL)
            if CONFIGS.get(row, "").endswith(("e2e_kitti.py", "e2e_no_le.py")):
                out.update(PAPER_LITERAL_E2E)
            if CONFIGS.get(row, "").endswith("e2e_kitti.py"):
                out.update(PAPER_LITERAL_LE)
        if row in self.fine_tunes:
            ft = self.fine_tunes[row]
            out["data.image_size"] = self.input_size(ft.factor)
            out.update({"train.init_from": str(run_dir(self.name, ft.source)), "optim.learning_rate": ft.lr,
                        **FINETUNE_FIXED, **ft.extra})
        return out

    def get_config(self, row: str) -> ml_collections.ConfigDict:
        """The full training config of a trained row: ``config_of(row)`` with ``train_overrides(row)``."""
        if row not in self.steps:
            raise ValueError(f"configs/paper/{self.name}.py: {row!r} is not a trained row of table "
                             f"{self.name!r}; its rows: {', '.join(self.steps)}")
        config = importlib.import_module("configs." + Path(self.config_of(row)).stem).get_config()
        for key, value in self.train_overrides(row).items():
            set_field(config, key, value)
        return config

    def source_row(self, name: str) -> str:
        """The trained row behind an eval row (itself, or a test-time row's source)."""
        rows = self.test_time_rows
        return rows[name].source if name in rows else name

    def eval_rows(self) -> list[tuple[str, dict]]:
        """``(name, entry)`` of every learned row (test-time rows after their run): ``entry`` is an
        ``eval.checkpoints`` entry without its name (``path``, and ``image_size`` / ``options``
        where a test-time row sets them)."""
        rows = []
        for row in self.steps:
            rows.append((row, {"path": str(run_dir(self.name, row))}))
            for name, tt in self.test_time_rows.items():
                if tt.source == row:
                    entry = {"path": str(run_dir(self.name, row))}
                    if tt.factor != 1:
                        entry["image_size"] = tuple(self.input_size(tt.factor))
                    if tt.head:
                        entry["options"] = dict(tt.head)
                    rows.append((name, entry))
        return rows

    def rows_needed(self, names: list[str]) -> list[str]:
        """The trained rows behind eval rows ``names``, with every fine-tune source they start from,
        in training order (what ``scripts/paper.py --rows`` trains)."""
        known = dict(self.eval_rows())
        bad = [n for n in names if n not in known]
        if bad:
            raise ValueError(f"--rows: {bad} not rows of table {self.name!r}; its rows: {', '.join(known)}")
        need = {row for name in names for row in self.lineage(self.source_row(name))}
        return [r for r in self.steps if r in need]

    def start_step(self, row: str) -> int:
        """Steps trained before a row's first step: the sum over its chain of fine-tune sources."""
        return sum(self.steps[src] for src in self.lineage(row)[1:])
