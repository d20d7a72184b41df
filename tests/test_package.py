"""The installed package: one top-level name, and the layering between the folders."""

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(folder: str) -> dict[str, set[str]]:
    """Every module imported by each file of a repository folder (absolute names)."""
    out = {}
    for path in (ROOT / folder).glob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names.add(node.module)
                names |= {f"{node.module}.{a.name}" for a in node.names}
        out[path.name] = names
    return out


def test_the_layers_import_downwards_only():
    cli_layer = ("gencorres.cli", "gencorres.api")
    for folder in ("models", "registration", "eval", "geometry"):
        for name, mods in _imports(folder).items():
            bad = [m for m in mods if m.startswith(cli_layer)]
            assert not bad, f"{folder}/{name} imports the command-line layer: {bad}"
    for name, mods in _imports("models").items():
        bad = [m for m in mods if m.startswith("gencorres.registration")]
        assert not bad, f"models/{name} imports registration: {bad}"
    for name, mods in _imports("eval").items():  # eval: nothing of ours but geometry
        bad = [m for m in mods if m.startswith("gencorres.") and not m.startswith(
            ("gencorres.eval", "gencorres.geometry"))]
        assert not bad, f"eval/{name} imports {bad}"
    for name, mods in _imports("registration").items():  # may decode shapes with models
        bad = [m for m in mods if m.startswith("gencorres.") and not m.startswith(
            ("gencorres.registration", "gencorres.models", "gencorres.geometry"))]
        assert not bad, f"registration/{name} imports {bad}"
    for name, mods in _imports("geometry").items():
        bad = [m for m in mods if m.startswith("gencorres.")
               and not m.startswith("gencorres.geometry")]
        assert not bad, f"geometry/{name} imports {bad}: geometry is the bottom layer"
    for folder in ("models", "registration", "eval", "geometry", "gencorres_cli"):
        for name, mods in _imports(folder).items():
            top = {m.split(".")[0] for m in mods}
            assert not top & {"models", "registration", "eval", "geometry", "gencorres_cli"}, \
                f"{folder}/{name} imports a folder by its repository name, not gencorres.*"


def test_the_wheel_installs_one_top_level_package(tmp_path):
    import shutil

    pytest.importorskip("setuptools")
    src = tmp_path / "src"  # a copy, so that the build leaves nothing in the checkout
    for d in ("gencorres_cli", "models", "registration", "eval", "geometry"):
        shutil.copytree(ROOT / d, src / d, ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("setup.cfg", "pyproject.toml", "README.md"):
        shutil.copy(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--no-build-isolation", "-q", "-w", str(tmp_path), str(src)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    if r.returncode != 0 and "No module named" in r.stderr:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("gencorres-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        top = {n.split("/")[0] for n in names}
        info = next(t for t in top if t.endswith(".dist-info"))
        assert top == {"gencorres", info}, top
        assert z.read(f"{info}/top_level.txt").decode().split() == ["gencorres"]
    for sub in ("models", "registration", "eval", "geometry"):
        assert f"gencorres/{sub}/__init__.py" in names
    assert "gencorres/cli.py" in names and "gencorres/api.py" in names


def test_the_api_is_importable_from_the_top_name():
    import gencorres

    for name in ("fit", "match", "evaluate", "evaluate_protocol", "show", "Run"):
        assert callable(getattr(gencorres, name)), name
    with pytest.raises(AttributeError):
        gencorres.no_such_thing  # noqa: B018
