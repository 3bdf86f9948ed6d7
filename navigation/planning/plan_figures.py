"""Section pictures of a planned screw: the views a surgeon checks a plan in.

Per screw, two sections through the screw axis (matplotlib, PNG):

- **axial**: the plane holding the axis and the vertebra's left-right direction (the
  transverse view: medial angle, pedicle walls left and right of the screw);
- **sagittal**: the plane holding the axis and the vertebra's superior direction (the
  lateral view: sagittal angle, the pedicle's cranial and caudal walls, the endplate).

Each shows the bone outline (the mesh cut by the plane, trimesh), the screw as drawn to scale,
the required margin around it (dashed), the entry, and the grade, margin and angles, in the
orientation a radiologist reads (stated on the picture): axial with the patient's left on the
image's right and anterior up; sagittal seen from the patient's left, anterior on the left.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from common.files import atomic_write
from navigation.screws import Trajectory


def section_planes(
    trajectory: Trajectory, axes_ct: np.ndarray
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The in-plane basis (along the screw, across it) of the axial and sagittal sections.

    Parameters
    ----------
    axes_ct : (3, 3) ndarray
        Rows: the vertebra's left, posterior and superior axes in ct.
    """
    d = trajectory.direction
    out = {}
    for name, k in (("axial", 0), ("sagittal", 2)):
        across = axes_ct[k] - (axes_ct[k] @ d) * d
        out[name] = (d, across / np.linalg.norm(across))
    return out


def _display_axes(
    view: str, normal: np.ndarray, axes_ct: np.ndarray
) -> tuple[np.ndarray, np.ndarray, str]:
    """The image's right and up directions (ct, unit, in the section plane) and the orientation
    as the picture states it. Axial, radiological: the patient's left on the image's right,
    anterior up (seen from the feet). Sagittal: superior up, anterior on the image's left (seen
    from the patient's left)."""
    left, posterior, superior = axes_ct

    def in_plane(u: np.ndarray) -> np.ndarray:
        u = u - (u @ normal) * normal
        return u / np.linalg.norm(u)

    if view == "axial":
        h = in_plane(left)
        v = np.cross(normal, h)
        v = v if v @ posterior < 0 else -v  # anterior up
        return h, v, "radiological: patient's left on the right, anterior up"
    v = in_plane(superior)
    h = np.cross(v, normal)
    h = h if h @ posterior > 0 else -h  # anterior on the left
    return h, v, "seen from the patient's left: anterior on the left, superior up"


def write_section_figures(
    mesh: trimesh.Trimesh,
    trajectory: Trajectory,
    axes_ct: np.ndarray,
    folder: str | Path,
    margin_mm: float,
    achieved: tuple[np.ndarray, np.ndarray] | None = None,
    achieved_text: str = "",
) -> list[Path]:
    """Write ``<name>_axial.png`` and ``<name>_sagittal.png`` for one screw into ``folder``.

    ``achieved``: the screw as placed, ``(entry, axis)`` in ct, drawn over the plan (its
    outline projected into each section), ``achieved_text`` (e.g. its grade) in the title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    stem = trajectory.name.replace(" ", "_")
    e = trajectory.entry_ct
    L, r = trajectory.screw.length_mm, 0.5 * trajectory.screw.diameter_mm
    written = []
    for view, (along, across) in section_planes(trajectory, axes_ct).items():
        normal = np.cross(along, across)
        section = mesh.section(plane_origin=e, plane_normal=normal)
        h, v, orientation = _display_axes(view, normal, axes_ct)

        def uv(points: np.ndarray, h: np.ndarray = h, v: np.ndarray = v) -> np.ndarray:
            rel = np.atleast_2d(points) - e
            return np.column_stack([rel @ h, rel @ v])

        fig, ax = plt.subplots(figsize=(5.0, 4.6), dpi=110)
        if section is not None:
            for line in section.discrete:
                xy = uv(line)
                ax.plot(xy[:, 0], xy[:, 1], color="0.2", lw=1.2)
        tip = e + L * along
        body = uv(np.array([e + r * across, tip + r * across, tip - r * across, e - r * across]))
        ax.add_patch(plt.Polygon(body, color="tab:blue", alpha=0.55, label="screw"))
        for s in (-1.0, 1.0):
            wall = uv(np.array([e, tip]) + s * (r + margin_mm) * across)
            ax.plot(wall[:, 0], wall[:, 1], ls="--", color="tab:orange", lw=0.9)
        if achieved is not None:
            _draw_placed(ax, uv, achieved, L, r)
        ax.plot([0.0], [0.0], "o", color="tab:red", ms=4, label="entry")
        ax.set_title(_title(trajectory, view, achieved_text), fontsize=9)
        ax.set_xlabel(f"mm from the entry; {orientation}", fontsize=8)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
        fig.tight_layout()
        path = folder / f"{stem}_{view}.png"
        atomic_write(path, lambda f, fig=fig: fig.savefig(f, format="png"), binary=True)
        plt.close(fig)
        written.append(path)
    return written


def _draw_placed(ax, uv, achieved: tuple[np.ndarray, np.ndarray], L: float, r: float) -> None:
    """The placed screw's outline (``achieved``: entry and axis in ct; ``uv`` projects ct
    points into the section's mm), length ``L`` and radius ``r`` (mm), drawn over the plan."""
    a_entry, a_axis = (np.asarray(x, float) for x in achieved)
    ends = uv(np.array([a_entry, a_entry + L * a_axis]))
    d2 = (ends[1] - ends[0]) / max(np.linalg.norm(ends[1] - ends[0]), 1e-9)
    n2 = np.array([-d2[1], d2[0]]) * r
    outline = np.array([ends[0] + n2, ends[1] + n2, ends[1] - n2, ends[0] - n2, ends[0] + n2])
    ax.plot(outline[:, 0], outline[:, 1], color="tab:green", lw=1.4, label="placed")


def _title(trajectory: Trajectory, view: str, achieved_text: str) -> str:
    """A section's title: the screw, its grade and margin, the view's angle (deg)."""
    info = trajectory.info
    m = info.get("margins", {})
    angle = info.get("medial_angle_deg" if view == "axial" else "sagittal_angle_deg")
    angle_text = (
        "" if angle is None else f", {'medial' if view == 'axial' else 'sagittal'} {angle:.1f} deg"
    )
    return (
        f"{trajectory.name}: {view}\n{trajectory.screw.name}, grade {m.get('grade', '?')}, "
        f"margin {m.get('margin_mm', float('nan')):.2f} mm{angle_text}"
        + (f"\n{achieved_text}" if achieved_text else "")
    )


def write_spine_overview(
    meshes: dict[str, trimesh.Trimesh], trajectories: list[Trajectory], path: str | Path
) -> Path:
    """One picture of a whole plan: every vertebra and every screw, projected coronally
    (radiological: as seen from the front, the patient's left on the image's right) and
    sagittally (anterior on the left), in ct (LPS) mm; each level named on its body."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8.0, 8.5), dpi=110, sharey=True)
    views = (
        ("coronal (patient's left on the right)", 0, "right <-  x (mm)  -> patient's left"),
        ("sagittal (anterior on the left)", 1, "anterior <-  y (mm)  -> posterior"),
    )
    for ax, (title, k, label) in zip(axes, views, strict=True):
        for name, mesh in meshes.items():
            v = np.asarray(mesh.vertices)[:: max(1, len(mesh.vertices) // 3000)]
            ax.scatter(v[:, k], v[:, 2], s=0.3, color="0.6")
            c = np.asarray(mesh.vertices).mean(axis=0)
            ax.text(float(c[k]), float(c[2]), name, fontsize=8, ha="center", va="center")
        for t in trajectories:
            ends = np.array([t.entry_ct, t.tip_ct])
            ax.plot(
                ends[:, k],
                ends[:, 2],
                lw=max(1.0, t.screw.diameter_mm * 0.6),
                color="tab:blue",
                solid_capstyle="butt",
            )
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(label)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("inferior <-  z (mm)  -> superior")
    fig.suptitle(f"{len(trajectories)} screws on {len(meshes)} levels", fontsize=11)
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda f: fig.savefig(f, format="png"), binary=True)
    plt.close(fig)
    return path
