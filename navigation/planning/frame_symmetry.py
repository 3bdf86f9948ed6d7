"""The left-right symmetry plane of a vertebra's surface (the first step of its frame,
:mod:`navigation.planning.vertebra_frame`): the plane whose mirror image of the surface lies
closest to the surface itself (robust mean of the mirrored points' distances, open3d unsigned
distance), started from the principal axes of the bone and the file's x axis, refined by
point-to-plane ICP of the mirrored surface (open3d closest points, scipy least squares)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from scipy.optimize import least_squares

from common.geometry import perpendicular_basis

SYMMETRY_SAMPLES = 1000
SAME_START_DEG = 10.0  # symmetry starts closer than this are one start
SYMMETRY_CAP_MM = 4.0  # robust cap on a mirrored point's distance (real bone is asymmetric)
SYMMETRY_ROUNDS = 30  # mirror ICP rounds at most
SYMMETRY_XTOL_RAD = 1e-5  # a round that turns the plane less than this
SYMMETRY_XTOL_MM = 1e-3  # and moves it less than this ends the fit


def unit(v: np.ndarray) -> np.ndarray:
    """The vector ``v`` (3,) scaled to length 1."""
    return v / np.linalg.norm(v)


def _sphere_direction(
    base: np.ndarray, x: np.ndarray, basis: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """The unit direction ``base`` turned by ``x[0]``, ``x[1]`` (rad, small) across it
    (``basis``: :func:`common.geometry.perpendicular_basis` of ``base``, when known)."""
    u, v = basis if basis is not None else perpendicular_basis(base)
    return unit(base + x[0] * u + x[1] * v)


def symmetry_plane(
    mesh: trimesh.Trimesh, scene: o3d.t.geometry.RaycastingScene, inside: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """The left-right symmetry plane: unit normal n and offset c (plane n.x = c), robust RMS.

    Started from the principal axes of the inside points and the file's x axis; the start
    with the smallest mirrored distance after refinement wins.
    """
    pts, _ = trimesh.sample.sample_surface(mesh, SYMMETRY_SAMPLES, seed=0)
    pts = np.asarray(pts)
    centre = inside.mean(axis=0)
    _, _, Vt = np.linalg.svd(inside - centre, full_matrices=False)
    starts = [np.array([1.0, 0.0, 0.0]), *Vt]

    def cost(n: np.ndarray, c: float) -> float:
        q = o3d.core.Tensor(mirror(pts, n, c).astype(np.float32))
        d = scene.compute_distance(q).numpy().astype(float)
        return float(np.mean(np.minimum(d, SYMMETRY_CAP_MM) ** 2))

    # Refine the two most promising starts only, and the second only when it is another
    # plane: within SAME_START_DEG of the first it converges to the same optimum (on real
    # vertebrae the file's x axis and the principal axis are 0.5-1.2 deg apart).
    starts = [unit(s) for s in starts]
    first = [cost(n0, float(centre @ n0)) for n0 in starts]
    order = list(np.argsort(first)[:2])
    if abs(starts[order[0]] @ starts[order[1]]) > np.cos(np.radians(SAME_START_DEG)):
        order = order[:1]
    face_normals = np.asarray(mesh.face_normals)
    best = None
    for k in order:
        n, c = mirror_icp(scene, face_normals, pts, starts[k], float(centre @ starts[k]))
        value = cost(n, c)
        if best is None or value < best[0]:
            best = (value, n, c)
    _, n, c = best
    if n[0] < 0:  # the file's +x side, as a start: the sign is fixed later by handedness
        n, c = -n, -c
    return n, float(c), float(np.sqrt(best[0]))


def mirror(points: np.ndarray, n: np.ndarray, c: float) -> np.ndarray:
    """Points (N, 3) mirrored in the plane n.x = c."""
    return points - 2.0 * ((points @ n) - c)[:, None] * n


def mirror_icp(
    scene: o3d.t.geometry.RaycastingScene,
    face_normals: np.ndarray,
    pts: np.ndarray,
    n0: np.ndarray,
    c0: float,
) -> tuple[np.ndarray, float]:
    """The plane (n, c) near ``(n0, c0)`` whose mirror image of ``pts`` lies on the surface:
    point-to-plane ICP (each round: the mirrored points' closest surface points, open3d; then
    the plane that puts the mirrored points on those points' tangent planes, scipy's
    Levenberg-Marquardt on the three plane parameters). Points farther than
    ``SYMMETRY_CAP_MM`` from the surface (real bone is asymmetric) do not pull, as in the
    robust cost. Some ten closest-point queries, where a simplex search on the cost takes a
    hundred distance queries; scipy and open3d offer no symmetry-plane fit, so the rounds are
    written here.
    """
    x = np.zeros(3)
    basis = perpendicular_basis(n0)
    for _ in range(SYMMETRY_ROUNDS):
        mirrored = mirror(pts, _sphere_direction(n0, x[:2], basis), c0 + x[2])
        found = scene.compute_closest_points(o3d.core.Tensor(mirrored.astype(np.float32)))
        q = found["points"].numpy().astype(float)
        normals = face_normals[found["primitive_ids"].numpy()]
        keep = np.linalg.norm(mirrored - q, axis=1) < SYMMETRY_CAP_MM
        if keep.sum() < 10:
            break
        p_k, q_k, nq_k = pts[keep], q[keep], normals[keep]

        def residual(y: np.ndarray, p_k=p_k, q_k=q_k, nq_k=nq_k) -> np.ndarray:
            moved = mirror(p_k, _sphere_direction(n0, y[:2], basis), c0 + y[2])
            return np.einsum("ij,ij->i", moved - q_k, nq_k)

        y = least_squares(residual, x, method="lm").x
        done = (
            np.abs(y[:2] - x[:2]).max() < SYMMETRY_XTOL_RAD and abs(y[2] - x[2]) < SYMMETRY_XTOL_MM
        )
        x = y
        if done:
            break
    return _sphere_direction(n0, x[:2], basis), float(c0 + x[2])
