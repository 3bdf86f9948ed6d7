"""The scene both independent benchmarks image (issue 35): the phantom's L1-L5 in a torso
(:mod:`phantoms.patient_world`), the pre-operative CT a spine protocol reconstructs of it (L2-L4
in a small field: the torso and the neighbouring levels run beyond it), L3's plan, and a tracked
C-arm whose recorded pose carries its marker's tracking error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PIXELS = 256  # registration's shots (as bench_fluoro)
# The C-arm marker's tracking error (an optical tracker's, per axis RMS) and where the marker
# sits (on the detector's housing: the C-arm frame's z = SID); at the isocentre, 400 mm away,
# 0.05 deg is 0.35 mm.
TRACKER_SIGMA_MM = 0.2
TRACKER_SIGMA_DEG = 0.05
CT_MARGIN_MM = np.array([90.0, 0.0, 8.0])  # the CT's field: x +/-90, z 8 mm past L2 and L4
CT_Y_MM = (-90.0, 110.0)  # anterior of the bodies to the air behind the back


@dataclass(frozen=True)
class Scene:
    phantom: object
    world: object
    ct: object
    T_ref_ct: np.ndarray
    plans: list  # L3's trajectories
    targets_ct: np.ndarray  # (N, 3) the planned entries and tips
    pedicles_ct: np.ndarray  # (2, 3) L3's isthmus centres


def build_scene(seed: int = 1, ct_seed: int = 0, ct_z_mm: tuple | None = None) -> Scene:
    """The phantom (``seed``), its world and CT (noise ``ct_seed``), L3's plan. The CT spans
    L2-L4 (8 mm beyond) cranio-caudally, or ``ct_z_mm`` (lo, hi) when given."""
    from navigation.planning.autoplan import plan_vertebra_full
    from phantoms.patient_world import Torso, patient_ct, patient_world
    from phantoms.spine import build_phantom
    from robot.transforms import invert_transform, transform_points

    phantom = build_phantom(["L1", "L2", "L3", "L4", "L5"], seed)
    levels = {r.name: r for r in phantom.levels}
    torso = Torso()
    world = patient_world([(r.name, r.outer, r.inner) for r in phantom.levels], torso)
    lo = np.minimum(levels["L2"].outer.bounds[0], levels["L4"].outer.bounds[0]) - CT_MARGIN_MM
    hi = np.maximum(levels["L2"].outer.bounds[1], levels["L4"].outer.bounds[1]) + CT_MARGIN_MM
    lo[0], hi[0] = -CT_MARGIN_MM[0], CT_MARGIN_MM[0]
    lo[1], hi[1] = CT_Y_MM
    if ct_z_mm is not None:
        lo[2], hi[2] = ct_z_mm
    ct = patient_ct(world, torso, lo, hi, np.random.default_rng(ct_seed))
    l3 = levels["L3"]
    plans = plan_vertebra_full(l3.outer, "L3").trajectories
    targets = np.array([p for t in plans for p in (t.entry_ct, t.tip_ct)])
    T = np.asarray(l3.truth["T_ct_level"])
    pedicles = transform_points(T, np.array([p["isthmus_center_mm"] for p in l3.truth["pedicles"]]))
    return Scene(phantom, world, ct, invert_transform(phantom.T_ct_ref), plans, targets, pedicles)


def tracked_carm(view: str, centre_ct: np.ndarray, rng: np.random.Generator, pixels: int):
    """A tracked C-arm's shot about ``centre_ct``: its true pose ``T_ct_carm`` and the pose its
    tracked marker records (the tracking error drawn from ``rng``), and the product's C-arm."""
    from navigation.imaging.carm import CArm, shot_at
    from phantoms.xray_sim import tracked_pose_error

    carm = CArm(pixels=pixels)
    true = shot_at(carm, view, centre_ct).T_ct_carm
    error = tracked_pose_error(
        rng, TRACKER_SIGMA_MM, TRACKER_SIGMA_DEG, np.array([0.0, 0.0, carm.sid_mm])
    )
    return carm, true, true @ error


def start_offset(rng: np.random.Generator, max_mm: float, max_deg: float) -> tuple:
    """A start's offset (4, 4; in ct, about the origin) drawn uniformly within ``max_mm`` and
    ``max_deg`` (each magnitude uniform, each direction uniform on the sphere), and the two
    magnitudes."""
    from scipy.spatial.transform import Rotation

    from robot.transforms import make_transform

    mm, deg = rng.uniform(0.0, max_mm), rng.uniform(0.0, max_deg)
    d, r = rng.normal(size=3), rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(deg) * r / np.linalg.norm(r)).as_matrix()
    return make_transform(R, mm * d / np.linalg.norm(d)), mm, deg
