"""Trained models shipped inside the package: ``load_predictor("kitti")`` with no training.

Each model is a folder ``fmat_jax/pretrained/<name>/`` with

* ``checkpoint/``: an inference checkpoint (orbax; the parameters and the run's config only, no
  optimizer state; ``fmat_jax.checkpoint.export_inference_checkpoint``), restored by
  :func:`fmat_jax.predict.load_predictor`;
* ``card.json``: the model card — one-line ``summary``, ``training_data``, ``license``,
  ``input_size``, ``recipe``, the ``commands`` that trained and exported it, the ``inference``
  options it runs with by default, optional named ``profiles`` (option sets over those defaults, chosen
  on val, e.g. ``"refined"``: the learned refiner's settings; :func:`profile`), and its measured
  ``results`` per test set (rows of the evaluation tables, with the command and date that produced them);
* ``README.md``: the same card for people (written from ``card.json`` by ``scripts/export_model.py``).

A card whose ``model`` is ``"refiner"`` (``kitti_refiner``, ``tum_refiner``) holds a learned refiner of
matches, not an F estimator: it runs as the ``subpix_refiner`` option of an E2E model
(``fmat_jax.refiner_lib.load_refiner``; ``load_predictor`` refuses it, saying so).

    from fmat_jax import pretrained
    pretrained.names()            # ['kitti', 'quickstart', ...]
    pretrained.card("kitti")      # the card as a dict
    pretrained.profile("tum_fine", "refined_roll")   # a named option set of its card
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["ROOT", "names", "path", "card", "is_name", "size_bytes", "profile"]

#: the folder that holds the shipped models
ROOT = Path(__file__).resolve().parent

_CARD, _CHECKPOINT = "card.json", "checkpoint"


def names() -> list[str]:
    """The shipped models, sorted (folders with a ``card.json`` and a ``checkpoint/``)."""
    return sorted(p.name for p in ROOT.iterdir() if (p / _CARD).is_file() and (p / _CHECKPOINT).is_dir())


def is_name(value: Any) -> bool:
    """Whether ``value`` looks like a model name (a bare word, not a path) rather than a folder."""
    s = str(value)
    return bool(s) and "/" not in s and "\\" not in s and not s.startswith(".") and not Path(s).exists()


def _unknown(name: str) -> ValueError:
    known = names()
    return ValueError(f"unknown pretrained model {name!r}; shipped models: {', '.join(known) if known else '(none)'} "
                      f"(or give a run directory)")


def path(name: str) -> Path:
    """The checkpoint folder of shipped model ``name``.

    Raises:
      ValueError: not a shipped model (the message lists the known ones).
    """
    d = ROOT / str(name) / _CHECKPOINT
    if not is_name(name) or not d.is_dir() or not (ROOT / str(name) / _CARD).is_file():
        raise _unknown(str(name))
    return d


def card(name: str) -> dict[str, Any]:
    """The model card of shipped model ``name`` (``card.json`` as a dict).

    Raises:
      ValueError: not a shipped model, or its card is not valid JSON (naming the file).
    """
    path(name)
    f = ROOT / name / _CARD
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{f}: not valid JSON ({e})") from None


def profile(name: str, which: str) -> dict[str, Any]:
    """The options of the card's profile ``which`` (``card(name)["profiles"][which]``, fields of
    ``fmat_jax.inference.INFERENCE_FIELDS``), to run over the card's ``inference`` defaults.

    Raises:
      ValueError: not a shipped model, or it has no such profile (the message lists its profiles).
    """
    profiles = card(name).get("profiles", {})
    if which not in profiles:
        have = ", ".join(sorted(profiles)) if profiles else "none"
        raise ValueError(f"{name}: no profile {which!r} in its card (its profiles: {have})")
    return dict(profiles[which])


def size_bytes(name: str) -> int:
    """Bytes on disk of shipped model ``name``'s checkpoint."""
    return sum(p.stat().st_size for p in path(name).rglob("*") if p.is_file())
