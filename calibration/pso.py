"""Particle swarm optimisation as in the paper (sec. IV-A, eq. 21), vectorised over particles.

``v <- w v + r1 c1 (Pb - x) + r2 c2 (Gb - x)``, ``x <- x + v`` with ``c1 = c2 = 2.0``, ``r1, r2``
uniform in [0, 1] per particle and coordinate, the inertia ``w`` decreasing linearly from a
large value (global search) to a small one (local search), positions clipped to the bounds and
velocities to a fraction of the range ("confined within a proper range for the speed of
convergence"). Hand-written: scipy has no particle swarm, and the paper's exact update rule is
the point of the comparison.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SwarmResult:
    """Best position, its objective value, and the best value after each iteration."""

    x: np.ndarray
    f: float
    history: np.ndarray
    evaluations: int


def particle_swarm(
    objective: Callable[[np.ndarray], np.ndarray],
    lower: np.ndarray,
    upper: np.ndarray,
    rng: np.random.Generator,
    particles: int = 80,
    iterations: int = 1500,
    inertia: tuple[float, float] = (0.9, 0.4),
    c1: float = 2.0,
    c2: float = 2.0,
    velocity_fraction: float = 0.2,
    initial: np.ndarray | None = None,
) -> SwarmResult:
    """Minimise ``objective`` over a box with the paper's particle swarm.

    Parameters
    ----------
    objective : callable
        Maps positions (particles, n) to values (particles,).
    lower, upper : (n,) ndarray
        Position bounds.
    rng : numpy Generator
    particles, iterations : int
    inertia : (float, float)
        Inertia weight at the first and at the last iteration.
    c1, c2 : float
        Acceleration coefficients (paper: 2.0 each).
    velocity_fraction : float
        Velocity bound as a fraction of the range.
    initial : (n,) ndarray, optional
        A position placed in the swarm (e.g. the current estimate, zero).
    """
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    span = upper - lower
    vmax = velocity_fraction * span
    x = lower + rng.random((particles, lower.size)) * span
    if initial is not None:
        x[0] = np.clip(initial, lower, upper)
    v = (rng.random(x.shape) * 2.0 - 1.0) * vmax
    f = objective(x)
    pbest, pbest_f = x.copy(), f.copy()
    g = int(np.argmin(f))
    gbest, gbest_f = x[g].copy(), float(f[g])
    history = np.empty(iterations)
    for it in range(iterations):
        w = inertia[0] + (inertia[1] - inertia[0]) * it / max(iterations - 1, 1)
        r1 = rng.random(x.shape)
        r2 = rng.random(x.shape)
        v = w * v + r1 * c1 * (pbest - x) + r2 * c2 * (gbest - x)
        np.clip(v, -vmax, vmax, out=v)
        x = np.clip(x + v, lower, upper)
        f = objective(x)
        better = f < pbest_f
        pbest[better], pbest_f[better] = x[better], f[better]
        g = int(np.argmin(pbest_f))
        if pbest_f[g] < gbest_f:
            gbest, gbest_f = pbest[g].copy(), float(pbest_f[g])
        history[it] = gbest_f
    return SwarmResult(gbest, gbest_f, history, particles * (iterations + 1))
