"""fmat_jax.io: atomic writes (all or nothing, nothing left behind) and the JSON conversion."""

from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from fmat_jax import io as fio


class TestAtomicWrite:
    def test_bytes_text_json(self, tmp_path):
        fio.atomic_write_bytes(tmp_path / "sub" / "a.bin", b"\x00\x01")  # the folder is created
        assert (tmp_path / "sub" / "a.bin").read_bytes() == b"\x00\x01"
        fio.atomic_write_text(tmp_path / "b.txt", "é\nx")
        assert (tmp_path / "b.txt").read_bytes() == "é\nx".encode()  # as given: no newline added
        obj = {"b": [1, 2.5], "a": None}
        fio.atomic_write_json(tmp_path / "c.json", obj, indent=1)
        assert (tmp_path / "c.json").read_text() == json.dumps(obj, indent=1)
        fio.atomic_write_json(tmp_path / "d.json", obj, sort_keys=True, newline=True)
        assert (tmp_path / "d.json").read_text() == '{"a": null, "b": [1, 2.5]}\n'
        assert sorted(p.name for p in tmp_path.rglob("*")) == ["a.bin", "b.txt", "c.json", "d.json", "sub"]
        assert stat.S_IMODE(os.stat(tmp_path / "b.txt").st_mode) == 0o644

    def test_overwrite_and_failure_leave_old_or_new(self, tmp_path, monkeypatch):
        path = tmp_path / "x.txt"
        fio.atomic_write_text(path, "old")
        fio.atomic_write_text(path, "new")
        assert path.read_text() == "new"

        def boom(src, dst):
            raise OSError("disk full")

        monkeypatch.setattr(fio.os, "replace", boom)
        with pytest.raises(OSError, match="disk full"):
            fio.atomic_write_text(path, "newer")
        assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["x.txt"]  # temp file removed

    def test_json_error_writes_nothing(self, tmp_path):
        with pytest.raises(ValueError, match="Out of range float"):
            fio.atomic_write_json(tmp_path / "n.json", {"x": math.nan}, allow_nan=False)
        assert list(tmp_path.iterdir()) == []
        fio.atomic_write_json(tmp_path / "n.json", {"x": math.nan})
        assert (tmp_path / "n.json").read_text() == '{"x": NaN}'


class TestToJsonable:
    def test_numpy_and_containers(self):
        value = {1: (np.float32(0.5), np.int64(3), np.bool_(True)), "a": np.arange(4).reshape(2, 2),
                 "p": Path("/x/y"), "s": "t", "n": None}
        out = fio.to_jsonable(value)
        assert out == {"1": [0.5, 3, True], "a": [[0, 1], [2, 3]], "p": "/x/y", "s": "t", "n": None}
        assert [type(v) for v in out["1"]] == [float, int, bool]
        assert json.loads(json.dumps(out)) == out

    def test_input_not_modified(self):
        value = {"a": [np.float64(1.0)]}
        fio.to_jsonable(value)
        assert type(value["a"][0]) is np.float64

    @pytest.mark.parametrize("x", [math.nan, np.float32("inf"), -math.inf])
    def test_nonfinite(self, x):
        assert fio.to_jsonable([x]) == [None]
        kept = fio.to_jsonable([x], nonfinite="keep")[0]
        assert type(kept) is float and (math.isnan(kept) if math.isnan(x) else kept == x)
        with pytest.raises(ValueError, match=r"^res\.a\[1\]: expected a finite number, found (nan|inf|-inf)"):
            fio.to_jsonable({"a": [0.0, x]}, nonfinite="raise", where="res")
        with pytest.raises(ValueError, match=r"^res\.a\[1\]: expected a finite number"):  # arrays too
            fio.to_jsonable({"a": np.array([0.0, x])}, nonfinite="raise", where="res")

    def test_unknown_objects(self):
        thing = object()
        assert fio.to_jsonable({"o": thing})["o"] is thing  # left for json's default=
        with pytest.raises(ValueError,
                           match=r"^meta\.o: expected a JSON value .* found object .*not JSON-serializable"):
            fio.to_jsonable({"o": thing}, strict=True, where="meta")
        cfg = ml_collections.ConfigDict({"lr": 1e-3, "size": (2, 3)})
        assert fio.to_jsonable({"c": cfg, "j": jnp.arange(3.0)}, strict=True) == {"c": {"lr": 1e-3, "size": [2, 3]},
                                                                                 "j": [0.0, 1.0, 2.0]}

    def test_bad_nonfinite(self):
        with pytest.raises(ValueError, match=r"nonfinite: expected one of \('null', 'keep', 'raise'\), got 'drop'"):
            fio.to_jsonable(1.0, nonfinite="drop")
