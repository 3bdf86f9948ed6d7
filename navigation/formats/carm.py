"""``carm-shot/1``: a C-arm shot, ``NAME.png`` (16-bit grey, bone and metal bright, as a
fluoroscope displays) beside ``NAME.json``: ``size_px`` [w, h], ``P`` (3x4, from the shot's
``frame`` to pixels: u right, v down, origin at the top-left pixel's centre), ``source_mm``
(the source in that frame), ``frame`` (``"ct"``, or ``"ref"`` for a tracked C-arm), ``view``,
``sid_mm``, ``pixel_mm`` (the detector's pixel; ``sid_mm`` is ``P``'s focal length times it,
for the reader's eye: readers take the intrinsics from ``P`` alone), and ``window``: the line
integrals (attenuation, dimensionless) that pixel values 0 and 65535 stand for, so
``L = lo + (value / 65535) (hi - lo)`` (docs/design.md section 6).

``marker`` shots are a tracked C-arm's shots of its calibration phantom, ``P`` the C-arm's
design (its nominal geometry in its marker's frame, which calibration refines):
``carm-phantom/1`` holds the phantom's beads and ``carm-calibration/1`` the calibration
(issue 35).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError
from common.files import atomic_write, numbers, read_json, required, write_json
from navigation.formats import CARM_CALIBRATION, CARM_PHANTOM, CARM_SHOT
from navigation.formats.fields import rigid_matrix
from navigation.imaging.carm import camera_centre, check_intrinsics, decompose

FRAMES = ("ct", "ref", "marker")
PATIENT_FRAMES = ("ct", "ref")  # what a shot of a patient is in
SOURCE_TOLERANCE_MM = 1.0  # P's centre and source_mm: one C-arm pose, not two


def sidecar(png: str | Path) -> Path:
    """The JSON beside a shot's PNG (``shot.png`` -> ``shot.json``)."""
    return Path(png).with_suffix(".json")


def write_shot(
    png: str | Path,
    line_integrals: np.ndarray,
    P: np.ndarray,
    source: np.ndarray,
    view: str,
    sid_mm: float,
    pixel_mm: float,
    window: tuple[float, float],
    frame: str = "ct",
    patient: str | None = None,
) -> tuple[Path, Path]:
    """Write the PNG (the line integrals through ``window``, 16-bit) and its JSON, each
    atomically; returns both paths. ``patient``: who the shot is of (a patient ID), when
    known."""
    import cv2

    lo, hi = window
    scaled = np.clip((line_integrals - lo) / (hi - lo), 0.0, 1.0)
    image = np.rint(scaled * 65535.0).astype(np.uint16)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError(str(png), "image", "an image OpenCV can encode as PNG", "refused")
    png = atomic_write(Path(png), lambda f: f.write(encoded.tobytes()), binary=True)
    h, w = image.shape
    meta = {
        "format": CARM_SHOT,
        "image": png.name,
        "size_px": [int(w), int(h)],
        "P": np.asarray(P, float).tolist(),
        "source_mm": np.asarray(source, float).tolist(),
        "frame": frame,
        "view": view,
        "sid_mm": float(sid_mm),
        "pixel_mm": float(pixel_mm),
        "window": [float(lo), float(hi)],
    }
    if patient is not None:
        meta["patient"] = str(patient)
    return png, write_json(sidecar(png), meta)


def read_shot(
    path: str | Path, frames: tuple[str, ...] = PATIENT_FRAMES
) -> tuple[np.ndarray, dict]:
    """A shot's line integrals (h, w) and its geometry (``P`` (3, 4), ``source_mm``, ``frame``,
    ``view``, ``size_px``, ``window``, ``sid_mm``, ``pixel_mm``, ``patient``: who it is of, or
    None, and ``saturated``: the pixels at the top of the window, (h, w) bool), from its PNG or
    its JSON.

    Raises
    ------
    InputError
        A missing or unreadable image or JSON, an image of another size than stated, a ``P``
        that is not a finite rank-3 3x4 or whose centre is not ``source_mm`` (within 1 mm: two
        poses in one file), an empty window, a ``patient`` that is not a text.
    """
    path = Path(path)
    meta_path = sidecar(path) if path.suffix.lower() == ".png" else path
    data = read_json(meta_path, (CARM_SHOT,))
    src = str(meta_path)
    P = numbers(required(data, "P", src), (3, 4), src, "P")
    if np.linalg.matrix_rank(P[:, :3]) < 3:
        raise InputError(src, "P", "a projection (its left 3x3 of rank 3)", "a singular matrix")
    source = numbers(required(data, "source_mm", src), (3,), src, "source_mm")
    centre = camera_centre(P)
    off = float(np.linalg.norm(centre - source))
    if not off <= SOURCE_TOLERANCE_MM:
        raise InputError(
            src, "source_mm", "the projection P's centre (one C-arm pose)", f"{off:.1f} mm away"
        )
    size = numbers(required(data, "size_px", src), (2,), src, "size_px")
    if np.any(size < 8) or np.any(size != np.round(size)):
        raise InputError(src, "size_px", "two whole numbers of at least 8", str(size.tolist()))
    check_intrinsics(decompose(P)[0], tuple(size.astype(int)), src)  # P holds the intrinsics
    window = numbers(required(data, "window", src), (2,), src, "window")
    if not window[1] > window[0]:
        raise InputError(src, "window", "[lo, hi] with hi > lo", str(window.tolist()))
    lengths = {}
    for key in ("sid_mm", "pixel_mm"):
        value = float(numbers(required(data, key, src), (), src, key))
        if not value > 0:
            raise InputError(src, key, "a positive length (mm)", str(value))
        lengths[key] = value
    frame = required(data, "frame", src)
    if frame not in frames:
        raise InputError(src, "frame", f"one of {frames}", repr(frame))
    image = _shot_image(data, meta_path, size, src, path.name if meta_path != path else None)
    patient = data.get("patient")
    if patient is not None and (not isinstance(patient, str) or not patient.strip()):
        raise InputError(src, "patient", "the patient's ID (a text)", repr(patient))
    top = 65535.0 if image.dtype == np.uint16 else 255.0
    L = window[0] + (image.astype(float) / top) * (window[1] - window[0])
    geometry = {
        "P": P,
        "source_mm": source,
        "frame": frame,
        "view": str(data.get("view", "")),
        "size_px": size.astype(int),
        "window": window,
        "saturated": image >= top,
        "patient": patient,
        **lengths,
    }
    return L, geometry


def _shot_image(
    data: dict, meta_path: Path, size: np.ndarray, src: str, given: str | None
) -> np.ndarray:
    """The shot's grey PNG (h, w), named by the JSON's ``image`` and beside it, of the size
    the JSON states; ``given``: the PNG the user named, which the JSON must describe (a JSON
    beside one PNG that names another is refused: its geometry is another image's)."""
    import cv2

    name = data.get("image", meta_path.with_suffix(".png").name)
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise InputError(src, "image", "the PNG's file name, beside the JSON", repr(name))
    if given is not None and name != given:
        raise InputError(src, "image", f"the PNG given ({given})", f"{name!r}: another image's")
    png = meta_path.parent / name
    if not png.is_file():
        raise InputError(src, "image", f"the shot's PNG beside its JSON ({name})", "no such file")
    image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2:
        raise InputError(src, "image", f"a grey PNG ({name})", "unreadable or in colour")
    if [image.shape[1], image.shape[0]] != size.astype(int).tolist():
        raise InputError(
            src, "size_px", f"the PNG's size ({image.shape[1]} x {image.shape[0]})", str(size)
        )
    return image


def read_shot_file(path: str | Path) -> dict:
    """The checked geometry of a shot (``spine-nav check``)."""
    return read_shot(path, FRAMES)[1]


def write_phantom(path: str | Path, phantom) -> Path:
    """Write a bead phantom (:class:`navigation.imaging.carm_calibration.BeadPhantom`) as
    ``carm-phantom/1``: ``{"frame": "marker", "beads": [{"name", "center_mm", "diameter_mm"}]}``."""
    beads = [
        {"name": n, "center_mm": c.tolist(), "diameter_mm": float(d)}
        for n, c, d in zip(phantom.names, phantom.centres_marker, phantom.diameters_mm, strict=True)
    ]
    return write_json(path, {"format": CARM_PHANTOM, "frame": "marker", "beads": beads})


def read_phantom(path: str | Path):
    """A ``carm-phantom/1`` file's :class:`~navigation.imaging.carm_calibration.BeadPhantom`.

    Raises
    ------
    InputError
        Fewer than 12 beads, beads in one plane (the DLT needs depth), a bead without a
        name, a repeated name, a diameter that is not positive, a frame other than ``marker``.
    """
    from navigation.imaging.carm_calibration import BeadPhantom

    src = str(path)
    data = read_json(path, (CARM_PHANTOM,))
    if required(data, "frame", src) != "marker":
        raise InputError(
            src, "frame", "marker (beads in the C-arm marker's frame)", repr(data["frame"])
        )
    beads = required(data, "beads", src)
    if not isinstance(beads, list) or len(beads) < 12:
        raise InputError(
            src,
            "beads",
            "a list of at least 12 beads",
            f"{len(beads) if isinstance(beads, list) else type(beads).__name__}",
        )
    names, centres, diameters = [], [], []
    for k, b in enumerate(beads):
        prefix = f"beads[{k}]."
        if not isinstance(b, dict):
            raise InputError(src, f"beads[{k}]", "an object", type(b).__name__)
        name = required(b, "name", src, prefix)
        if not isinstance(name, str) or not name or name in names:
            raise InputError(src, prefix + "name", "a name of its own", repr(name))
        names.append(name)
        centres.append(
            numbers(required(b, "center_mm", src, prefix), (3,), src, prefix + "center_mm")
        )
        d = float(numbers(required(b, "diameter_mm", src, prefix), (), src, prefix + "diameter_mm"))
        if not 0 < d <= 20:
            raise InputError(src, prefix + "diameter_mm", "a bead's diameter, 0-20 mm", str(d))
        diameters.append(d)
    X = np.array(centres)
    spread = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    if spread[2] < 1.0:
        raise InputError(
            src, "beads", "beads in two planes or more (depth for the DLT)", "one plane"
        )
    return BeadPhantom(X, np.array(diameters), tuple(names))


def write_calibration(path: str | Path, cal, sources: dict) -> Path:
    """Write a C-arm calibration (:class:`navigation.imaging.carm_calibration.CArmCalibration`) as
    ``carm-calibration/1``, with ``sources`` (the shots and the phantom it came from)."""
    from navigation.tolerances import TOL

    return write_json(
        path,
        {
            "format": CARM_CALIBRATION,
            "sid_mm": cal.sid_mm,
            "pixel_mm": cal.pixel_mm,
            "focal_px": cal.focal_px,
            "principal_point_px": np.asarray(cal.principal_px, float).tolist(),
            "size_px": [cal.size_px, cal.size_px],
            "T_carm_marker": np.asarray(cal.T_carm_marker, float).tolist(),
            "source_mm": cal.source_marker().tolist(),
            "detector_centre_mm": cal.detector_marker().tolist(),
            "rms_px": cal.rms_px,
            "max_px": cal.max_px,
            "rms_bound_px": TOL.max_carm_rms_px,
            "beads": cal.beads,
            "shots": cal.shots,
            **sources,
        },
    )


def read_calibration(path: str | Path):
    """A ``carm-calibration/1`` file's
    :class:`~navigation.imaging.carm_calibration.CArmCalibration`.

    Raises
    ------
    InputError
        A ``T_carm_marker`` that is not rigid, lengths that are not positive, a principal point
        off the detector, a ``sid_mm`` that is not the focal length times the pixel, or a
        reprojection RMS over ``TOL.max_carm_rms_px`` (a fit the product would have refused).
    """
    from navigation.imaging.carm_calibration import CArmCalibration
    from navigation.tolerances import TOL

    src = str(path)
    data = read_json(path, (CARM_CALIBRATION,))
    T = rigid_matrix(data, "T_carm_marker", src)
    value = {}
    for key in ("focal_px", "pixel_mm", "sid_mm", "rms_px", "max_px"):
        value[key] = float(numbers(required(data, key, src), (), src, key))
    for key in ("focal_px", "pixel_mm", "sid_mm"):
        if not value[key] > 0:
            raise InputError(src, key, "a positive number", str(value[key]))
    if abs(value["focal_px"] * value["pixel_mm"] - value["sid_mm"]) > 0.01:
        raise InputError(src, "sid_mm", "focal_px times pixel_mm", str(value["sid_mm"]))
    size = numbers(required(data, "size_px", src), (2,), src, "size_px")
    if size[0] != size[1] or size[0] < 8 or size[0] != round(size[0]):
        raise InputError(src, "size_px", "a square detector's [n, n], n >= 8", str(size.tolist()))
    pp = numbers(required(data, "principal_point_px", src), (2,), src, "principal_point_px")
    if np.any(pp < 0) or np.any(pp > size - 1):
        raise InputError(src, "principal_point_px", "a point on the detector", str(pp.tolist()))
    if not value["rms_px"] <= TOL.max_carm_rms_px:
        raise InputError(
            src,
            "rms_px",
            f"a reprojection RMS of at most {TOL.max_carm_rms_px:g} px",
            str(value["rms_px"]),
        )
    return CArmCalibration(
        value["focal_px"],
        pp,
        value["pixel_mm"],
        int(size[0]),
        T,
        value["rms_px"],
        value["max_px"],
        *(_count(data, key, src) for key in ("beads", "shots")),
    )


def _count(data: dict, key: str, source: str) -> int:
    """``data[key]``, a whole number of at least 1."""
    value = float(numbers(required(data, key, source), (), source, key))
    if value < 1 or value != round(value):
        raise InputError(source, key, "a whole number of at least 1", str(value))
    return int(value)
