"""3D Slicer's own readers and writers (the ``slicer-core`` wheel) in a venv of their own.

slicer-core brings VTK 9.6 (about 1 GB installed), which the product does not need and whose
``vtk`` would clash with nothing here but is kept apart all the same: the tests run Slicer in
its own interpreter (:func:`run_slicer`) on files the product wrote, and compare. The venv is
created once, on first use (``make test`` does it first: ``python tests/slicer_env.py``), under
``~/.cache/spine-nav/`` (``SPINE_NAV_SLICER_VENV`` overrides), named by the pinned version.

Run as a script it creates the venv and says what it did; when the package index has no
slicer-core it says so and exits 0 (the tests then skip, naming the reason).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SLICER_CORE = "slicer-core==5.13.31053.0"
PROBE = Path(__file__).resolve().parent / "slicer_probe.py"


def venv_path() -> Path:
    default = Path.home() / ".cache" / "spine-nav" / f"slicer-core-{SLICER_CORE.split('==')[1]}"
    return Path(os.environ.get("SPINE_NAV_SLICER_VENV", default))


def python() -> Path:
    return venv_path() / "bin" / "python"


def ensure() -> tuple[Path | None, str]:
    """The venv's python, created when missing; or None and why (the index lacks the wheel)."""
    folder = venv_path()
    done = folder / ".installed"
    if done.exists():
        return python(), "cached"
    folder.parent.mkdir(parents=True, exist_ok=True)
    base = getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base, "-m", "venv", "--clear", str(folder)], check=True, capture_output=True)
    pip = subprocess.run(
        [str(python()), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
         SLICER_CORE],
        capture_output=True,
        text=True,
    )  # fmt: skip
    if pip.returncode != 0:
        said = [line for line in pip.stderr.splitlines() if line.startswith("ERROR")]
        reason = said[-1] if said else pip.stderr.strip()[-200:]
        if "No matching distribution" in reason or "Could not find a version" in reason:
            return None, f"the package index has no {SLICER_CORE}: {reason}"
        raise RuntimeError(f"pip install {SLICER_CORE} failed: {reason}")
    done.write_text(SLICER_CORE + "\n")
    return python(), "created"


def run_slicer(jobs: list[dict], timeout_s: float = 600.0) -> list[dict]:
    """Run ``jobs`` in Slicer's interpreter (:mod:`slicer_probe`); their results, in order."""
    exe, _ = ensure()
    if exe is None:
        raise RuntimeError("slicer-core is not installed")
    p = subprocess.run(
        [str(exe), str(PROBE)],
        input=json.dumps(jobs),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if p.returncode != 0:
        raise RuntimeError(f"slicer_probe failed: {p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    exe, how = ensure()
    if exe is None:
        print(f"slicer-core not installed: {how} (the interoperability tests will skip)")
    else:
        print(f"slicer-core venv {how}: {venv_path()}")
