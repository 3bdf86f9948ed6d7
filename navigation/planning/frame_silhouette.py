"""A vertebra's silhouettes, in which its canal shows as the one enclosed hole on the midline
(the canal's axis and outline in :mod:`navigation.planning.vertebra_frame`): the mesh's
projection with every triangle filled (OpenCV), the inside voxels' projection, the hole
nearest the midline (scipy), and the mesh simplified for silhouettes (open3d)."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
from scipy import ndimage

SILHOUETTE_MM = 0.5  # pixel size of the canal silhouettes
OUTLINE_VOXEL_MM = 0.75


def silhouette(
    vertices: np.ndarray, faces: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Filled projection of the mesh on the (u, v) plane (every triangle filled, OpenCV);
    image indexed [u, v] and its origin (mm)."""
    uv = np.column_stack([vertices @ u, vertices @ v])
    lo = uv.min(axis=0) - 3.0
    px = np.round((uv - lo) / SILHOUETTE_MM * 4.0).astype(np.int32)  # 2 bits of sub-pixel
    shape = tuple((np.ceil((uv.max(axis=0) - lo + 3.0) / SILHOUETTE_MM)).astype(int))
    img = np.zeros((shape[1], shape[0]), np.uint8)
    cv2.fillPoly(img, list(px[faces]), 1, lineType=cv2.LINE_8, shift=2)
    return img.T.astype(bool), lo


def voxel_silhouette(
    inside: np.ndarray, u: np.ndarray, v: np.ndarray, pixel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Projection of the inside voxels on the (u, v) plane at ``pixel`` (the voxels' spacing),
    the gaps of the grid's aliasing closed: a fast silhouette for searching directions."""
    # Each coordinate as its own contiguous array: a reduction along the short axis of an
    # (N, 2) array is several times slower in numpy, and the values are the same.
    pu, pv = inside @ u, inside @ v
    lo = np.array([pu.min(), pv.min()]) - 3.0 * pixel
    i, j = np.floor((pu - lo[0]) / pixel).astype(int), np.floor((pv - lo[1]) / pixel).astype(int)
    img = np.zeros((i.max() + 4, j.max() + 4), bool)
    img[i, j] = True
    return ndimage.binary_closing(img, iterations=1), lo


def canal_hole(
    sil: np.ndarray, lo: np.ndarray, u_mid: float, pixel: float = SILHOUETTE_MM
) -> np.ndarray | None:
    """Pixels (K, 2) of the enclosed hole nearest the midline u = u_mid, or None."""
    holes = ndimage.binary_fill_holes(sil) & ~sil
    labels, n = ndimage.label(holes)
    if n == 0:
        return None
    best, best_area = None, 0
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        ij = np.argwhere(labels[sl] == lab) + [sl[0].start, sl[1].start]
        u = lo[0] + pixel * ij[:, 0]
        if u.min() > u_mid or u.max() < u_mid:  # the canal straddles the midline
            continue
        if len(ij) > best_area:
            best, best_area = ij, len(ij)
    return best


def outline_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A copy of a mesh (vertices (N, 3), faces (F, 3)) simplified by vertex clustering on a
    grid of 0.75 mm (open3d; the grid starts at the vertices' lower bounds, so it moves with
    the frame the vertices are given in) for silhouettes: the outline moves by less than a
    pixel and filling is faster."""
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, float)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )
    small = legacy.simplify_vertex_clustering(OUTLINE_VOXEL_MM)
    return np.asarray(small.vertices), np.asarray(small.triangles)
