"""The trained runs an evaluation has rows for: the ``workdir`` run and the entries of
``config.eval.checkpoints``, each a :class:`RunEntry` (a run or shipped model, an optional input
size, optional inference options), loaded by :func:`load_runs` through
:func:`fmat_jax.predict.load_predictor`.

A config declares the entries as dicts::

    c.eval.checkpoints = (
        {"name": "e2e", "path": "runs/e2e_kitti"},
        {"name": "e2e@2x", "path": "runs/e2e_kitti", "image_size": (256, 832)},
        {"name": "e2e+cons", "path": "kitti", "options": {"consensus_hypotheses": 512}},
    )

and so does the command line (``--config.eval.checkpoints="({'name': 'e2e', 'path': 'runs/x'},)"``,
a tuple: mind the trailing comma). There an entry may also be the text
``"name=path[@HxW][?field=value&...]"`` (:meth:`RunEntry.parse`), the short form of the same fields.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import ml_collections

from fmat_jax.evaluation.settings import eval_settings
from fmat_jax.inference import INFERENCE_FIELDS, InferenceOptions, parse_overrides
from fmat_jax.predict import Predictor, load_predictor, parse_image_size

__all__ = ["ENTRY_FIELDS", "RunEntry", "LoadedRun", "run_entries", "load_runs"]

#: the fields of a ``config.eval.checkpoints`` entry (``name`` and ``path`` required)
ENTRY_FIELDS = ("name", "path", "image_size", "options")


@dataclasses.dataclass(frozen=True)
class RunEntry:
    """One trained run to evaluate, validated on construction.

    Attributes:
      name: the row's name in the tables (non-empty).
      path: a run directory, its ``checkpoints`` dir, one step dir, or a shipped model's name
        (:func:`fmat_jax.predict.load_predictor`).
      image_size: ``(H, W)`` to run the network at instead of its training size (size-free models
        only), or None; given as ``(H, W)`` or ``"HxW"``, positive multiples of 8.
      options: inference settings to run with, fields of :data:`fmat_jax.inference.INFERENCE_FIELDS`
        to numbers or booleans (``load_predictor``'s ``overrides``).
      where: (constructor only) where the entry comes from, for the error messages.

    Raises:
      ValueError: an empty name or path, a bad image size, an option that is not an inference field
        or not a number / boolean; the message names ``where``, the entry and the field.
    """

    name: str
    path: str
    image_size: tuple[int, int] | None = None
    options: Mapping[str, bool | int | float | str] = dataclasses.field(default_factory=dict)
    where: dataclasses.InitVar[str] = "run entry"

    def __post_init__(self, where: str) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"{where} field 'name': expected a non-empty string, found {self.name!r}")
        label = f"{where} ({self.name!r})"
        if not isinstance(self.path, (str, os.PathLike)) or not str(self.path).strip():
            raise ValueError(f"{label} field 'path': expected a run directory or a shipped model's name, "
                             f"found {self.path!r}")
        object.__setattr__(self, "path", str(self.path))
        if self.image_size is not None:
            object.__setattr__(self, "image_size", parse_image_size(self.image_size, f"{label} field 'image_size'"))
        if not isinstance(self.options, Mapping):
            raise ValueError(f"{label} field 'options': expected a dict of inference fields, found {self.options!r}")
        for key in self.options:
            if key not in INFERENCE_FIELDS:
                raise ValueError(f"{label} field 'options': {key!r} cannot be changed after training; expected "
                                 f"one of {list(INFERENCE_FIELDS)}")
        InferenceOptions.from_overrides(self.options, f"{label} field 'options'")  # values in range, before any load
        object.__setattr__(self, "options", dict(self.options))

    @classmethod
    def from_config(cls, value: Any, where: str = "eval.checkpoints entry") -> RunEntry:
        """An entry of ``config.eval.checkpoints``: a dict of :data:`ENTRY_FIELDS`, the text form
        (:meth:`parse`) or a :class:`RunEntry`.

        Raises:
          ValueError: anything else, an unknown or missing field, or a bad value (naming ``where``).
        """
        if isinstance(value, RunEntry):
            return value
        if isinstance(value, str):
            return cls.parse(value, where)
        if isinstance(value, ml_collections.ConfigDict):
            value = value.to_dict()
        if not isinstance(value, Mapping):
            raise ValueError(f"{where}: expected a dict with fields {list(ENTRY_FIELDS)} (name and path required) "
                             f"or the text 'name=path[@HxW][?field=value&...]', found {value!r}")
        label = f"{where} ({value['name']!r})" if "name" in value else where
        unknown = sorted(str(k) for k in value if k not in ENTRY_FIELDS)
        if unknown:
            raise ValueError(f"{label}: unknown field(s) {unknown}; expected fields {list(ENTRY_FIELDS)}")
        missing = [k for k in ("name", "path") if k not in value]
        if missing:
            raise ValueError(f"{label}: missing field(s) {missing}; name and path are required, found {dict(value)!r}")
        return cls(value["name"], value["path"], value.get("image_size"), value.get("options") or {}, where=where)

    @classmethod
    def parse(cls, text: str, where: str = "eval.checkpoints entry") -> RunEntry:
        """The entry written as text: ``"name=path"``, then optionally ``"@HxW"`` (``image_size``)
        and ``"?field=value&field=value"`` (``options``, :func:`fmat_jax.inference.parse_overrides`),
        e.g. ``"e2e@2x=runs/e2e_w8pt@256x832?consensus_hypotheses=512"``.

        Raises:
          ValueError: text of another form, or a bad size or option (naming ``where`` and ``text``).
        """
        name, sep, path = str(text).partition("=")
        if not sep or not name.strip() or not path.strip():
            hint = (" (on the command line, one dict entry needs a trailing comma: \"({...},)\")"
                    if text in ENTRY_FIELDS else "")
            raise ValueError(f"{where}: expected a dict or the text 'name=path', 'name=path@HxW' or "
                             f"'name=path[@HxW]?field=value&...', found {text!r}{hint}")
        label = f"{where} {text!r}"
        path, _, query = path.strip().partition("?")
        options = parse_overrides(query, label)
        size = None
        m = re.fullmatch(r"(.+)@(\d+x\d+)", path)
        if m:
            path, size = m.group(1), m.group(2)
        return cls(name.strip(), path, size, options, where=label)


class LoadedRun(NamedTuple):
    """A run with a row in the tables: its name, where it was loaded from and its predictor."""

    name: str
    path: str
    predictor: Predictor


def _check_unique(names: Sequence[str]) -> None:
    dup = sorted({n for n in names if list(names).count(n) > 1})
    if dup:
        raise ValueError(f"eval.checkpoints: run names must be unique, found {dup} more than once "
                         f"(names: {list(names)})")


def run_entries(config: ml_collections.ConfigDict) -> tuple[RunEntry, ...]:
    """The entries of ``config.eval.checkpoints`` (:meth:`RunEntry.from_config`), ``where`` =
    ``eval.checkpoints[i]``.

    Raises:
      ValueError: a bad entry (naming its index, name and field) or two entries of one name.
    """
    entries = tuple(RunEntry.from_config(v, f"eval.checkpoints[{i}]")
                    for i, v in enumerate(eval_settings(config)["checkpoints"]))
    _check_unique([e.name for e in entries])
    return entries


def load_runs(config: ml_collections.ConfigDict, workdir: str | os.PathLike | None,
              run_name: str | None = None) -> tuple[list[LoadedRun], list[str]]:
    """The trained runs to evaluate, and notes for the report.

    ``workdir`` (named ``run_name``, default its model's name) without a checkpoint is not an
    error: a note says that only the non-learned rows are evaluated. The entries of
    ``config.eval.checkpoints`` (:func:`run_entries`) are all checked before any of them loads,
    and each must load.

    Raises:
      ValueError: a bad or duplicate ``eval.checkpoints`` entry (the ``workdir`` row's name
        included), or a checkpoint that does not fit its config; FileNotFoundError: an
        ``eval.checkpoints`` path without a checkpoint.
    """
    entries = run_entries(config)
    runs: list[LoadedRun] = []
    notes: list[str] = []
    if workdir is not None:
        wd = Path(workdir)
        try:
            if not ((wd / "checkpoints").is_dir() or (wd / "last").is_dir() or (wd / "best").is_dir()
                    or (wd / "_CHECKPOINT_METADATA").is_file()):
                raise FileNotFoundError(f"{wd} has no checkpoints/ folder")
            predictor = load_predictor(wd)
        except FileNotFoundError as e:
            notes.append(f"No checkpoint in {wd} ({e}): evaluating the non-learned rows only.")
        else:
            runs.append(LoadedRun(run_name or predictor.name, str(wd), predictor))
    _check_unique([r.name for r in runs] + [e.name for e in entries])
    for entry in entries:
        runs.append(LoadedRun(entry.name, entry.path,
                              load_predictor(entry.path, image_size=entry.image_size, overrides=entry.options)))
    return runs, notes
