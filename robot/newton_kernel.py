"""Compiled Newton-Raphson kernel for the six leg equations (numba).

Written as explicit loops and compiled with numba because the FK budget (<= 50 us for one pose,
>= 2e5 poses/s batched) is below what array-at-a-time numpy reaches on 6x6 systems: numpy
spends ~1-20 us of call overhead per operation on arrays this small (``np.cross`` alone
~20 us), and a Newton step needs dozens of them. The 6x6 solve is Gaussian elimination with
partial pivoting, inlined so that a singular Jacobian is reported per pose instead of raising
out of the whole batch.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from robot.tolerances import TOL

SINGULAR_PIVOT = TOL.singular_pivot


@numba.njit(cache=True)
def _solve6(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Solve the 6x6 system A x = b in place (A and b are overwritten); False if singular."""
    n = 6
    for c in range(n):
        pivot = c
        best = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > best:
                best = abs(A[r, c])
                pivot = r
        if best < SINGULAR_PIVOT:
            return False
        if pivot != c:
            for k in range(n):
                A[c, k], A[pivot, k] = A[pivot, k], A[c, k]
            b[c], b[pivot] = b[pivot], b[c]
        for r in range(c + 1, n):
            f = A[r, c] / A[c, c]
            for k in range(c, n):
                A[r, k] -= f * A[c, k]
            b[r] -= f * b[c]
    for r in range(n - 1, -1, -1):
        s = b[r]
        for k in range(r + 1, n):
            s -= A[r, k] * x[k]
        x[r] = s / A[r, r]
    return True


@numba.njit(cache=True)
def _linearise(
    base: np.ndarray,
    platform: np.ndarray,
    lengths: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    k: int,
    J: np.ndarray,
    rhs: np.ndarray,
    rp: np.ndarray,
) -> float:  # pragma: no cover - compiled
    """Pose ``k``'s leg residuals (``rhs`` = -(|R p_i + t - b_i| - l_i)) and their Jacobian
    ``J`` (rows ``[u_i, (R p_i) x u_i]``), in place; returns the largest |residual| (inf
    when one is NaN)."""
    res = 0.0
    for i in range(6):
        for a in range(3):
            rp[a] = (
                R[k, a, 0] * platform[i, 0]
                + R[k, a, 1] * platform[i, 1]
                + R[k, a, 2] * platform[i, 2]
            )
        lx = rp[0] + t[k, 0] - base[i, 0]
        ly = rp[1] + t[k, 1] - base[i, 1]
        lz = rp[2] + t[k, 2] - base[i, 2]
        length = math.sqrt(lx * lx + ly * ly + lz * lz)
        ri = length - lengths[k, i]
        rhs[i] = -ri
        if abs(ri) > res or ri != ri:
            res = abs(ri) if ri == ri else math.inf
        ux, uy, uz = lx / length, ly / length, lz / length
        J[i, 0] = ux
        J[i, 1] = uy
        J[i, 2] = uz
        J[i, 3] = rp[1] * uz - rp[2] * uy
        J[i, 4] = rp[2] * ux - rp[0] * uz
        J[i, 5] = rp[0] * uy - rp[1] * ux
    return res


@numba.njit(cache=True)
def _twist(R: np.ndarray, t: np.ndarray, k: int, step: np.ndarray) -> None:  # pragma: no cover
    """Apply the twist ``step`` = [v, omega] to pose ``k``: t += v, R <- exp([omega]x) R."""
    t[k, 0] += step[0]
    t[k, 1] += step[1]
    t[k, 2] += step[2]
    wx, wy, wz = step[3], step[4], step[5]
    theta = math.sqrt(wx * wx + wy * wy + wz * wz)
    if theta < 1e-8:
        a_coef = 1.0 - theta * theta / 6.0
        b_coef = 0.5 - theta * theta / 24.0
    else:
        a_coef = math.sin(theta) / theta
        b_coef = (1.0 - math.cos(theta)) / (theta * theta)
    # exp([w]x) = I + a [w]x + b [w]x^2, with [w]x^2 = w w^T - |w|^2 I (Rodrigues).
    E00 = 1.0 + b_coef * (wx * wx - theta * theta)
    E11 = 1.0 + b_coef * (wy * wy - theta * theta)
    E22 = 1.0 + b_coef * (wz * wz - theta * theta)
    E01 = -a_coef * wz + b_coef * wx * wy
    E10 = a_coef * wz + b_coef * wx * wy
    E02 = a_coef * wy + b_coef * wx * wz
    E20 = -a_coef * wy + b_coef * wx * wz
    E12 = -a_coef * wx + b_coef * wy * wz
    E21 = a_coef * wx + b_coef * wy * wz
    for c in range(3):
        r0, r1, r2 = R[k, 0, c], R[k, 1, c], R[k, 2, c]
        R[k, 0, c] = E00 * r0 + E01 * r1 + E02 * r2
        R[k, 1, c] = E10 * r0 + E11 * r1 + E12 * r2
        R[k, 2, c] = E20 * r0 + E21 * r1 + E22 * r2


@numba.njit(cache=True)
def newton_legs(
    base: np.ndarray,
    platform: np.ndarray,
    lengths: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    tol: float,
    max_iter: int,
    converged: np.ndarray,
    iterations: np.ndarray,
    residual: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Batched Newton on ``|R p_i + t - b_i| = l_i``; R (N,3,3) and t (N,3) updated in place.

    The Jacobian rows are ``[u_i, (R p_i) x u_i]`` against the twist ``[v, omega]`` in the base
    frame; the rotation update is ``R <- exp([omega]x) R`` (Rodrigues).
    """
    n = lengths.shape[0]
    J = np.empty((6, 6))
    rhs = np.empty(6)
    step = np.empty(6)
    rp = np.empty(3)
    for k in range(n):
        for it in range(max_iter + 1):
            res = _linearise(base, platform, lengths, R, t, k, J, rhs, rp)
            residual[k] = res
            if res < tol:
                converged[k] = True
                break
            if it == max_iter or not res < 1e6:
                break
            if not _solve6(J, rhs, step):
                break
            _twist(R, t, k, step)
            iterations[k] += 1
