"""Helpers for anatomy tests: the real vertebrae in ``tests/data/anatomy``, and label maps written
from meshes (:mod:`phantoms.volumes`)."""

from __future__ import annotations

from pathlib import Path

from navigation.formats.mesh import load_mesh
from phantoms.volumes import voxel_affine, write_label_map

ANATOMY = (
    Path(__file__).resolve().parent / "data" / "anatomy"
)  # in the repository, with its licence
HUMAN_LEVELS = ("L2", "L3", "L4", "L5")


def human_path(level: str) -> Path:
    """A real human vertebra (``tests/data/anatomy/human_mean_<level>.stl``)."""
    return ANATOMY / f"human_mean_{level}.stl"


def human(level: str):
    return load_mesh(human_path(level))


__all__ = ["ANATOMY", "HUMAN_LEVELS", "human", "human_path", "voxel_affine", "write_label_map"]
