"""The views of the 3D review: where the camera stands, the bone cut open, labels in the scene.

meshcat's camera orbits its target at the origin with three.js's y up, so a view is made by
turning the scene, not the camera: the ``review`` node maps ct (mm, LPS) to metres with the
view's look direction along -x and its up along z, and the camera stands on +x. A per-screw
view cuts the screw's vertebra with a plane through the screw (trimesh) and draws the cut's
outline, so the screw is seen against the pedicle's wall; a label (a texture drawn with
Pillow: meshcat 0.3.2 has no text geometry) carries the grade and the margin into the view.
"""

from __future__ import annotations

import io

import numpy as np
import trimesh

from robot.transforms import make_transform

# The camera's field of view (meshcat's default perspective camera, degrees).
CAMERA_FOV_DEG = 75.0
VIEWS = ("overview", "axis", "side")


def view_rotation(look_ct: np.ndarray, up_ct: np.ndarray) -> np.ndarray:
    """R_view_ct (3, 3): ``look_ct`` (the direction the camera looks in) to -x, ``up_ct``
    (made orthogonal to it) to +z."""
    look = np.asarray(look_ct, float) / np.linalg.norm(look_ct)
    up = np.asarray(up_ct, float) - (np.asarray(up_ct, float) @ look) * look
    up /= np.linalg.norm(up)
    return np.vstack([-look, np.cross(up, -look), up])


def set_view(
    vis, centre_ct: np.ndarray, look_ct: np.ndarray, up_ct: np.ndarray, distance_m: float
) -> None:
    """Turn and scale the ``review`` node so the camera, ``distance_m`` from ``centre_ct``,
    looks along ``look_ct`` with ``up_ct`` up on the screen."""
    R = view_rotation(look_ct, up_ct)
    T = np.eye(4)
    T[:3, :3] = 0.001 * R
    T[:3, 3] = -0.001 * (R @ np.asarray(centre_ct, float))
    vis["review"].set_transform(T)
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    # The camera's "rotated" frame is three.js's y-up: world (x, y, z) is (x, -z, y) there.
    vis["/Cameras/default/rotated/<object>"].set_property("position", [distance_m, 0.0, 0.0])


def fit_distance_m(extent_mm: float, margin: float = 1.25) -> float:
    """Camera distance (m) at which ``extent_mm`` fills the view's height, with a margin."""
    half = np.deg2rad(0.5 * CAMERA_FOV_DEG)
    return float(margin * 0.0005 * extent_mm / np.tan(half))


def cut_open(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, normal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh's part on the ``normal`` side of the plane, and the cut's outline as line
    segments (2K, 3) (trimesh; the cut is left open, its inside drawn double-sided)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    kept = trimesh.intersections.slice_mesh_plane(mesh, normal, origin)
    lines = trimesh.intersections.mesh_plane(mesh, normal, origin)
    return (
        np.asarray(kept.vertices, np.float32),
        np.asarray(kept.faces, np.uint32),
        np.asarray(lines, np.float32).reshape(-1, 3),
    )


def label_png(lines: list[str]) -> tuple[bytes, float]:
    """A PNG of text lines (dark on an opaque light panel, sized to the text) and its height /
    width ratio."""
    from PIL import Image, ImageDraw, ImageFont

    size = 40
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow before 10.1 has one bitmap size
        font = ImageFont.load_default()
    width = int(max(font.getlength(t) for t in lines) + size * 0.8)
    height = int(size * 1.35 * len(lines) + size * 0.6)
    img = Image.new("RGB", (width, height), (250, 250, 245))
    draw = ImageDraw.Draw(img)
    for k, text in enumerate(lines):
        draw.text((size * 0.4, size * 0.3 + k * size * 1.35), text, fill=(20, 20, 20), font=font)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue(), height / width


def draw_label(vis, path: str, lines: list[str], distance_m: float) -> None:
    """A text panel in the view's upper left, facing the camera (on +x at ``distance_m``),
    halfway between the camera and its target (in front of the scene), in metres."""
    import meshcat.geometry as g

    png, aspect = label_png(lines)
    x = 0.5 * distance_m
    half_h = (distance_m - x) * np.tan(np.deg2rad(0.5 * CAMERA_FOV_DEG))  # visible there
    height = 0.075 * half_h * len(lines) + 0.05 * half_h  # text of about 1/27 of the view
    width = height / aspect
    vis[path].set_object(
        g.Box([width, height, 1e-6]),
        g.MeshBasicMaterial(map=g.ImageTexture(image=g.PngImage(png))),
    )
    # Box x -> screen right (+y), y -> screen up (+z), z -> toward the camera (+x).
    R = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    centre = np.array([x, -1.25 * half_h + 0.5 * width, 0.92 * half_h - 0.5 * height])
    vis[path].set_transform(make_transform(R, centre))


def screw_view(
    view: str,
    entry_ct: np.ndarray,
    axis_ct: np.ndarray,
    length_mm: float,
    axes_ct: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Look direction, up, centre, and the cutting plane (origin, normal: the part kept) of a
    screw's view. ``axes_ct`` rows: the vertebra's left, posterior and superior axes in ct.

    - ``axis``: looking down the screw from behind its entry, cranial up; the bone cut across
      the screw at a third of its length (the pedicle's ring around the screw);
    - ``side``: the axial section through the screw seen from above (cranial), posterior up;
      the bone's cranial half removed, so the medial and lateral walls show beside the screw.
    """
    axis = np.asarray(axis_ct, float) / np.linalg.norm(axis_ct)
    _, posterior, superior = np.asarray(axes_ct, float)
    mid = entry_ct + 0.5 * length_mm * axis
    if view == "axis":
        origin = entry_ct + length_mm / 3.0 * axis
        return axis, superior, origin, origin, axis
    if view == "side":
        normal = superior - (superior @ axis) * axis  # the axial plane holding the screw
        normal /= np.linalg.norm(normal)
        return -normal, posterior, mid, mid, -normal
    raise ValueError(f"view: expected one of {VIEWS}, got {view!r}")
