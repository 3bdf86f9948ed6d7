"""The fiducial localisation error the data show, against the one the user stated.

Registration's checks are scaled by an FLE; a stated FLE that is wrong makes them refuse good
sets (stated too small) or wave through bad ones (stated too large). The residuals of a
rigid fit carry their own estimate: with isotropic FLE (RMS 3D, of both localisations
together) each residual component has variance ``FLE^2 / 3``, and the sum of the squared
residuals of ``N`` points over that variance follows a chi-square of ``3N - 6`` degrees of
freedom (Fitzpatrick, West & Maurer 1998, ``<FRE^2> = (1 - 2/N) <FLE^2>``; Sibson 1979). So

    FLE_hat^2 = 3 SSR / (3N - 6)

with the two-sided ``1 - p`` range ``3 SSR / chi2.ppf(1 - p/2)`` to ``3 SSR / chi2.ppf(p/2)``.
A stated FLE outside that range is implausible for these data. Over a session (several
registrations with one pointer and one CT), :func:`pool` adds the sums and the freedoms.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from navigation.tolerances import TOL

PLAUSIBLE, TOO_SMALL, TOO_LARGE = "plausible", "too small", "too large"


@dataclass(frozen=True)
class FleEstimate:
    """The FLE a fit's residuals show (mm, RMS 3D), its range and the stated one's verdict.

    Attributes
    ----------
    fle_mm : float
        Point estimate ``sqrt(3 SSR / dof)``.
    low_mm, high_mm : float
        The two-sided ``1 - TOL.p_fle`` range.
    dof : int
        ``3N - 6`` (summed over pooled fits).
    ssr_mm2 : float
        Sum of the squared residuals (mm^2).
    stated_mm : float
    verdict : str
        :data:`PLAUSIBLE`, :data:`TOO_SMALL` (the stated FLE is below the range) or
        :data:`TOO_LARGE` (above it).
    """

    fle_mm: float
    low_mm: float
    high_mm: float
    dof: int
    ssr_mm2: float
    stated_mm: float
    verdict: str
    registrations: int = 1

    def sentence(self) -> str:
        """One line for the user when the stated FLE is implausible."""
        over = f" over {self.registrations} registrations" if self.registrations > 1 else ""
        return (
            f"the residuals{over} show an FLE of {self.fle_mm:.2f} mm (plausible range "
            f"{self.low_mm:.2f}-{self.high_mm:.2f} mm, {self.dof} degrees of freedom): the "
            f"stated {self.stated_mm:g} mm is {self.verdict}"
        )


def estimate_from_sums(
    ssr_mm2: float, dof: int, stated_mm: float, p: float | None = None
) -> FleEstimate:
    """The FLE estimate and verdict from a sum of squared residuals and its freedoms
    (``p``: the two-sided probability outside the range, ``TOL.p_fle`` unless given)."""
    from scipy.stats import chi2

    p = TOL.p_fle if p is None else p
    if dof < 1:
        raise ValueError(f"an FLE estimate needs at least one degree of freedom, got {dof}")
    ssr = float(ssr_mm2)
    point = float(np.sqrt(3.0 * ssr / dof))
    low = float(np.sqrt(3.0 * ssr / chi2.ppf(1.0 - p / 2.0, dof)))
    high = float(np.sqrt(3.0 * ssr / chi2.ppf(p / 2.0, dof)))
    verdict = TOO_SMALL if stated_mm < low else TOO_LARGE if stated_mm > high else PLAUSIBLE
    return FleEstimate(point, low, high, int(dof), ssr, float(stated_mm), verdict)


def estimate_fle(residuals_mm: np.ndarray, stated_mm: float, p: float | None = None) -> FleEstimate:
    """The FLE a rigid fit's residuals show.

    Parameters
    ----------
    residuals_mm : (N, 3) or (N,) ndarray
        The fit's residual vectors, or their lengths (mm), N >= 3.
    """
    r = np.asarray(residuals_mm, dtype=float)
    ssr = float(np.sum(r**2))
    return estimate_from_sums(ssr, 3 * len(r) - 6, stated_mm, p)


def pool(estimates: list[FleEstimate], stated_mm: float) -> FleEstimate:
    """One estimate from several fits with the same pointer and images (a session)."""
    pooled = estimate_from_sums(
        sum(e.ssr_mm2 for e in estimates), sum(e.dof for e in estimates), stated_mm
    )
    return replace(pooled, registrations=sum(e.registrations for e in estimates))
