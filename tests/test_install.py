"""The wheel built from the repository is the product: installed into a fresh venv with no
editable finder and no repository on the path, ``spine-nav`` runs.

The fresh venv reaches the already-installed pinned dependencies through one ``.pth`` file that
lists a folder of links to the test venv's third-party packages only (not its editable finder,
not its ``spine-nav`` metadata), so the test needs no network and no second copy of open3d.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIRST_PARTY = ("common", "robot", "calibration", "navigation", "phantoms", "workflow")
# What the test venv holds for the editable install of the repository itself.
OWN = re.compile(r"^(__editable__.*|spine_nav-.*\.dist-info|__pycache__)$")


def _repo_files() -> set[str]:
    """Every first-party module and data file of the repository, as wheel paths."""
    files = set()
    for top in FIRST_PARTY:
        for path in (ROOT / top).rglob("*"):
            if "__pycache__" in path.parts or not path.is_file():
                continue
            if path.suffix == ".py" or path.parent.name == "data":
                files.add(path.relative_to(ROOT).as_posix())
    return files


def _source_copy(folder: Path) -> Path:
    """The files a wheel is built from, copied: a build in the repository would leave its
    ``build/`` there, and a stale one would hide a module the package list leaves out."""
    for top in FIRST_PARTY:
        shutil.copytree(ROOT / top, folder / top, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, folder / name)
    return folder


def _third_party_links(folder: Path) -> Path:
    """A folder of links to every entry of this venv's site-packages except the repository's
    own (editable finder, its .pth, its metadata)."""
    folder.mkdir()
    for site in dict.fromkeys((sysconfig.get_path("purelib"), sysconfig.get_path("platlib"))):
        for entry in Path(site).iterdir():
            if OWN.match(entry.name) or entry.suffix == ".pth" or (folder / entry.name).exists():
                continue
            (folder / entry.name).symlink_to(entry)
    return folder


def _run(cmd: list, cwd: Path, env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the fresh venv, a clean environment, a working folder outside the repository, the
    wheel), the wheel built from the repository and installed into the venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["SPINE_NAV_CACHE"] = str(tmp / "cache")
    built = _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
        + ["-w", tmp / "dist", _source_copy(tmp / "source")],
        tmp,
        env,
    )
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp / "dist").glob("spine_nav-*.whl")
    venv = tmp / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp, env)
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    site = _run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp, env)
    links = _third_party_links(tmp / "third-party")
    Path(site.stdout.strip(), "third-party.pth").write_text(f"{links}\n")
    pip = [sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "-q"]
    done = _run([*pip, wheel], tmp, env)
    assert done.returncode == 0, done.stderr
    work = tmp / "work"
    work.mkdir()
    return venv, env, work, wheel


@pytest.mark.slow  # builds a wheel and a venv: tens of seconds
def test_the_wheel_holds_every_module_and_data_file(installed):
    *_, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = sorted(_repo_files() - names)
    assert not missing, f"left out of the wheel: {missing}"
    assert not [n for n in names if n.startswith(("tests/", "benchmarks/", "examples/"))]


@pytest.mark.slow
def test_the_installed_wheel_imports_from_its_venv_with_its_pinned_dependencies(installed):
    venv, env, work, _ = installed
    probe = (
        "import importlib, importlib.metadata as md, json, sys\n"
        f"mods = {[*FIRST_PARTY, 'navigation.formats', 'workflow.cli']!r}\n"
        "files = {m: importlib.import_module(m).__file__ for m in mods}\n"
        "pins = [r.split(';')[0] for r in md.requires('spine-nav')]\n"
        "wrong = [p for p in pins if '==' in p and p.split('==')[1] != "
        "md.version(p.split('==')[0])]\n"
        "finders = [type(f).__name__ for f in sys.meta_path if 'ditable' in type(f).__name__]\n"
        "print(json.dumps({'files': files, 'wrong': wrong, 'finders': finders, "
        "'path': sys.path}))\n"
    )
    p = _run([venv / "bin" / "python", "-c", probe], work, env)
    assert p.returncode == 0, p.stderr
    found = json.loads(p.stdout)
    for module, file in found["files"].items():
        assert Path(file).resolve().is_relative_to(venv.resolve()), (module, file)
    assert found["wrong"] == [] and found["finders"] == []
    assert str(ROOT) not in found["path"]


@pytest.mark.slow
def test_the_installed_command_runs(installed):
    venv, env, work, _ = installed
    command = venv / "bin" / "spine-nav"
    shown = _run([command, "--help"], work, env)
    assert shown.returncode == 0 and "usage: spine-nav" in shown.stdout, shown.stderr
    ik = _run([command, "robot", "ik", "--pose", "0,0,10,0,0,0"], work, env)
    assert ik.returncode == 0, ik.stderr
    answer = json.loads(ik.stdout)
    assert len(answer["legs_mm"]) == 6 and answer["limits"]["ok"]
    assert answer["pose"]["z_mm"] == pytest.approx(10.0, abs=1e-9)
    listed = _run([command, "check", "--list"], work, env)
    assert listed.returncode == 0, listed.stderr
    assert "stewart-robot/1" in listed.stdout and "screw-catalogue" in listed.stdout
    # The learned FK seed shipped as package data (robot/data) is found in the venv: no
    # training (that would write a cache entry).
    fk = _run([command, "robot", "fk", "--legs", "0,0,0,0,0,0"], work, env)
    assert fk.returncode == 0 and json.loads(fk.stdout)["limits"]["ok"], fk.stderr
    assert not Path(env["SPINE_NAV_CACHE"]).exists()
