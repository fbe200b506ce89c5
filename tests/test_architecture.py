"""docs/ARCHITECTURE.md against the tree: every module it names exists, every module of the package,
the command lines, ``scripts/``, ``benchmarks/`` and ``tools/`` is named, and each row's "imports from the
project" column is what the module's code imports (imports inside functions included)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = Path("docs") / "ARCHITECTURE.md"
PROJECT_PACKAGES = ("fmat_jax", "configs", "tools")


def module_rows(text: str, where: str = str(DOC)) -> dict[str, tuple[set[str], int]]:
    """The rows of every table whose header starts with ``module``: path → (listed imports, line).

    The first cell holds one backticked path (a file, or a folder ending in ``/``); the third lists
    project modules relative to ``fmat_jax`` (``data.features``, ``configs.base``), comma-separated,
    or ``–`` for none. Folder rows keep their third cell unparsed (an empty set here).

    Raises:
      ValueError: a row that does not have that form, or a path named twice (file and line given).
    """
    rows: dict[str, tuple[set[str], int]] = {}
    in_table = False
    for n, line in enumerate(text.splitlines(), 1):
        if not line.startswith("|"):
            in_table = False
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == "module":
            in_table = True
            continue
        if not in_table or set(cells[0]) <= set("-: "):
            continue
        m = re.fullmatch(r"`([^`]+)`", cells[0])
        if m is None or len(cells) != 3:
            raise ValueError(f"{where}:{n}: expected '| `path` | owns | imports |', found {line!r}")
        path = m.group(1)
        if path in rows:
            raise ValueError(f"{where}:{n}: {path} is named twice (first on line {rows[path][1]})")
        listed: set[str] = set()
        if not path.endswith("/") and cells[2] not in ("–", "-"):
            listed = {name.strip().strip("`") for name in cells[2].split(",")}
        rows[path] = (listed, n)
    return rows


def tree_modules(root: Path) -> set[str]:
    """Every module the document must name: ``fmat_jax/**/*.py``, ``scripts/*.py``,
    ``benchmarks/*.py``, ``tools/*.py``, ``train.py`` and ``eval.py`` (paths relative to ``root``)."""
    files = [*root.glob("fmat_jax/**/*.py"), *root.glob("scripts/*.py"), *root.glob("benchmarks/*.py"),
             *root.glob("tools/*.py"),
             root / "train.py", root / "eval.py"]
    return {p.relative_to(root).as_posix() for p in files if p.is_file()}


def _is_module(root: Path, dotted: str) -> bool:
    p = root.joinpath(*dotted.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def project_imports(root: Path, relpath: str) -> set[str]:
    """The project modules a file imports, anywhere in its code, named as the document names them.

    ``from fmat_jax.data import features`` and ``from fmat_jax.data.features import read_gray`` are
    both ``data.features``; ``from fmat_jax import models`` is ``models`` (the package);
    ``from configs import base`` is ``configs.base``. Relative imports resolve against the file's
    package.
    """
    path = root / relpath
    tree = ast.parse(path.read_text(), filename=str(path))
    package = list(Path(relpath).with_suffix("").parts[:-1])
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] in PROJECT_PACKAGES}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            if base.split(".")[0] not in PROJECT_PACKAGES:
                continue
            for a in node.names:
                name = f"{base}.{a.name}"
                found.add(name if _is_module(root, name) else base)
    own = ".".join(Path(relpath).with_suffix("").parts).removesuffix(".__init__")
    found.discard(own)
    return {name.removeprefix("fmat_jax.") for name in found}


def problems(root: Path, doc: Path = DOC) -> list[str]:
    """What is wrong between ``root / doc`` and the tree under ``root``, one line per problem."""
    rows = module_rows((root / doc).read_text(), where=str(doc))
    out = []
    for path, (_, line) in sorted(rows.items()):
        target = root / path
        if not (target.is_dir() if path.endswith("/") else target.is_file()):
            out.append(f"{doc}:{line}: names {path}, which does not exist")
    for path in sorted(tree_modules(root) - set(rows)):
        out.append(f"{doc}: {path} is a module of the tree but is in no table")
    for path, (listed, line) in sorted(rows.items()):
        if path.endswith("/") or not (root / path).is_file():
            continue
        actual = project_imports(root, path)
        if listed != actual:
            extra, missing = sorted(listed - actual), sorted(actual - listed)
            out.append(f"{doc}:{line}: {path} imports {sorted(actual) or '–'}; the table lists "
                       f"{sorted(listed) or '–'} (not imported: {extra or '–'}; "
                       f"imported, not listed: {missing or '–'})")
    return out


def test_architecture_names_every_module_and_only_existing_ones():
    assert problems(ROOT) == []


def test_the_tables_cover_the_package_scripts_and_benchmarks():
    rows = module_rows((ROOT / DOC).read_text())
    for prefix in ("fmat_jax/", "fmat_jax/data/", "fmat_jax/models/", "scripts/", "benchmarks/", "tools/"):
        assert any(p.startswith(prefix) for p in rows), prefix
    assert {"train.py", "eval.py"} <= set(rows)


def imports_of(root: Path, relpath: str, top: str) -> bool:
    """Whether the file imports the top-level package ``top`` (``import top.x``, ``from top import x``)."""
    tree = ast.parse((root / relpath).read_text(), filename=relpath)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == top for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] == top:
            return True
    return False


def test_orbax_is_imported_by_one_module_only():
    importers = sorted(p for p in tree_modules(ROOT) if imports_of(ROOT, p, "orbax"))
    assert importers == ["fmat_jax/checkpoint/orbax_io.py"]


def test_the_import_finder_sees_both_forms(tmp_path):
    _write(tmp_path, {"a.py": "def f():\n    import orbax.checkpoint as ocp\n",
                      "b.py": "from orbax import checkpoint\n",
                      "c.py": "from . import orbax\nimport orbaxish\n"})
    assert [imports_of(tmp_path, f, "orbax") for f in ("a.py", "b.py", "c.py")] == [True, True, False]


# ---------------------------------------------------------------------------- the checker itself


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def _doc(*rows: str) -> str:
    return "\n".join(["# x", "", "| module | owns | imports from the project |", "|---|---|---|", *rows, ""])


@pytest.fixture
def tree(tmp_path):
    _write(tmp_path, {
        "fmat_jax/__init__.py": "",
        "fmat_jax/geometry.py": "import numpy as np\n",
        "fmat_jax/metrics.py": "from fmat_jax.geometry import skew\n",
        "fmat_jax/data/__init__.py": "",
        "fmat_jax/data/pipeline.py": "from . import npgeom\n\ndef f():\n    from fmat_jax import metrics\n",
        "fmat_jax/data/npgeom.py": "",
        "configs/__init__.py": "",
        "configs/base.py": "",
        "train.py": "from fmat_jax import metrics\nfrom configs import base\n",
        "eval.py": "",
    })
    return tmp_path


GOOD = [
    "| `fmat_jax/__init__.py` | p | – |",
    "| `fmat_jax/geometry.py` | g | – |",
    "| `fmat_jax/metrics.py` | m | geometry |",
    "| `fmat_jax/data/__init__.py` | d | – |",
    "| `fmat_jax/data/pipeline.py` | p | data.npgeom, metrics |",
    "| `fmat_jax/data/npgeom.py` | n | – |",
    "| `train.py` | t | metrics, configs.base |",
    "| `eval.py` | e | – |",
]


def test_checker_accepts_a_true_document(tree):
    _write(tree, {"docs/ARCHITECTURE.md": _doc(*GOOD)})
    assert problems(tree) == []


def test_checker_finds_a_named_module_that_does_not_exist(tree):
    _write(tree, {"docs/ARCHITECTURE.md": _doc(*GOOD, "| `fmat_jax/config_utils.py` | c | – |")})
    (found,) = problems(tree)
    assert "fmat_jax/config_utils.py, which does not exist" in found and ":13:" in found


def test_checker_finds_a_module_missing_from_the_tables(tree):
    _write(tree, {"docs/ARCHITECTURE.md": _doc(*GOOD[:-1]), "scripts/paper.py": ""})
    assert sorted(problems(tree)) == [f"{DOC}: eval.py is a module of the tree but is in no table",
                                      f"{DOC}: scripts/paper.py is a module of the tree but is in no table"]


def test_checker_finds_wrong_import_arrows(tree):
    rows = [r.replace("| data.npgeom, metrics |", "| geometry |") for r in GOOD]
    _write(tree, {"docs/ARCHITECTURE.md": _doc(*rows)})
    (found,) = problems(tree)
    assert "fmat_jax/data/pipeline.py imports ['data.npgeom', 'metrics']" in found
    assert "not imported: ['geometry']" in found and "imported, not listed: ['data.npgeom', 'metrics']" in found


def test_malformed_rows_are_refused_with_their_line():
    with pytest.raises(ValueError, match=r"doc.md:6: expected '\| `path` \| owns \| imports \|'"):
        module_rows(_doc("| `a.py` | x | – |", "| a.py | x | – |"), where="doc.md")
    with pytest.raises(ValueError, match=r"doc.md:7: a.py is named twice \(first on line 5\)"):
        module_rows(_doc("| `a.py` | x | – |", "| `b.py` | x | – |", "| `a.py` | y | – |"), where="doc.md")


def test_integration_marker_follows_the_tests_source(tmp_path):
    """conftest marks a test ``integration`` when its body starts a subprocess or trains, or it
    uses a trained-run fixture; other tests stay in the quick loop (``-m "not integration"``)."""
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    (tmp_path / "test_fake.py").write_text(
        "import subprocess, sys\n\n"
        "def test_unit():\n    assert 1 + 1 == 2\n\n"
        "def test_runs_a_process():\n    subprocess.run([sys.executable, '-c', 'pass'], check=True)\n\n"
        "def test_uses_the_trained_run(tiny_trained_run):\n    pass\n")
    res = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                          "-m", "integration", str(tmp_path)], capture_output=True, text=True, cwd=tmp_path,
                         timeout=120)
    found = {line.split("::")[-1] for line in res.stdout.splitlines() if "::" in line}
    assert found == {"test_runs_a_process", "test_uses_the_trained_run"}, res.stdout + res.stderr
