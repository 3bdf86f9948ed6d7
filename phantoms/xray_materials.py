"""X-ray physics for the validation projector (:mod:`phantoms.xray_sim`): the materials' linear
attenuation against photon energy, a fluoroscope's tube spectrum and its detector's energy
response.

Mass attenuation coefficients (cm^2/g, total with coherent scattering) at 20-100 keV are the
NIST tables' values (Hubbell & Seltzer, "X-Ray Mass Attenuation Coefficients", NIST Standard
Reference Database 126; ICRU-44 tissue compositions), rounded to three or four figures and
interpolated log-log between the tabulated energies (as the tables are meant to be). Cancellous
bone is a mixture by volume of cortical bone and red marrow (taken as skeletal muscle), as the
trabecular volume fraction makes it.

The spectrum: Kramers' bremsstrahlung (photons per keV ~ (kVp - E) / E) through the tube's
aluminium and copper filtration; the detector integrates energy (a CsI scintillator: the signal
is E times the fraction of photons its 0.6 mm absorb). Characteristic lines are left out (at
90 kVp tungsten's K lines carry a few % of the fluence).

Written by hand: the tables are data; no maintained Python library ships them without a
deep-learning or Monte-Carlo stack (xraylib, spekpy are not on this machine's index list).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ENERGIES_KEV = np.array([20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 100.0])
# material -> (density g/cm^3, mass attenuation cm^2/g at ENERGIES_KEV)
TABLES = {
    "water": (1.00, (0.8096, 0.3756, 0.2683, 0.2269, 0.2059, 0.1837, 0.1707)),
    "adipose": (0.95, (0.5970, 0.3190, 0.2414, 0.2098, 0.1932, 0.1740, 0.1625)),
    "muscle": (1.05, (0.8205, 0.3783, 0.2685, 0.2262, 0.2048, 0.1823, 0.1693)),
    "skin": (1.09, (0.7922, 0.3725, 0.2657, 0.2247, 0.2040, 0.1820, 0.1691)),
    "cortical": (1.92, (4.001, 1.331, 0.6655, 0.4242, 0.3148, 0.2229, 0.1855)),
    "titanium": (4.506, (15.85, 4.972, 2.214, 1.213, 0.7661, 0.4052, 0.2721)),
    "aluminium": (2.699, (3.441, 1.128, 0.5685, 0.3681, 0.2778, 0.2018, 0.1704)),
    "copper": (8.96, (33.79, 10.49, 4.862, 2.613, 1.593, 0.7630, 0.4584)),
    "carbon": (1.60, (0.4420, 0.2562, 0.2076, 0.1871, 0.1753, 0.1610, 0.1514)),
    # CsI above the I and Cs K edges (33.2, 36.0 keV) but for 20-30 keV (below them).
    "csi": (4.51, (18.0, 6.5, 22.0, 12.3, 7.70, 3.70, 2.10)),
}
CANCELLOUS_BONE_FRACTION = 0.2  # trabecular bone volume fraction (lumbar: 0.1-0.3)
CT_ENERGY_KEV = 70.0  # a 120 kVp CT's effective energy: the HU the phantom's CT is given
AIR = "air"


def mu_per_mm(material: str, energies_kev: np.ndarray) -> np.ndarray:
    """Linear attenuation (1/mm) of ``material`` at ``energies_kev`` (E,) (0 for air)."""
    e = np.asarray(energies_kev, float)
    if material == AIR:
        return np.zeros_like(e)
    if material == "cancellous":
        f = CANCELLOUS_BONE_FRACTION
        return f * mu_per_mm("cortical", e) + (1.0 - f) * mu_per_mm("muscle", e)
    density, table = TABLES[material]
    mass = np.exp(np.interp(np.log(e), np.log(ENERGIES_KEV), np.log(table)))
    return density * mass / 10.0  # 1/cm -> 1/mm


def hounsfield(material: str, energy_kev: float = CT_ENERGY_KEV) -> float:
    """The material's CT number (HU) at a CT's effective energy."""
    mu, water = (float(mu_per_mm(m, np.array([energy_kev]))[0]) for m in (material, "water"))
    return 1000.0 * (mu - water) / water


@dataclass(frozen=True)
class Spectrum:
    """A fluoroscope's beam: tube voltage, filtration, the energy bins it is sampled in, and the
    detector's scintillator.

    Attributes
    ----------
    kvp : tube voltage (kV): the spectrum's end point.
    al_mm, cu_mm : the tube's filtration (inherent and added).
    bin_kev : the bins' width (keV); bins from 20 keV to ``kvp``.
    csi_mm : the detector's CsI thickness (its absorption weights each energy).
    """

    kvp: float = 90.0
    al_mm: float = 3.0
    cu_mm: float = 0.1
    bin_kev: float = 10.0
    csi_mm: float = 0.6

    def energies(self) -> np.ndarray:
        """Bin centres (E,) keV."""
        return np.arange(20.0 + self.bin_kev / 2, self.kvp, self.bin_kev)

    def weights(self) -> np.ndarray:
        """Each bin's share (E,) of the detector's signal in air (sums to 1): photons (Kramers,
        filtered) times energy times the scintillator's absorption."""
        e = self.energies()
        photons = (self.kvp - e) / e
        photons *= np.exp(
            -mu_per_mm("aluminium", e) * self.al_mm - mu_per_mm("copper", e) * self.cu_mm
        )
        absorbed = 1.0 - np.exp(-mu_per_mm("csi", e) * self.csi_mm)
        w = photons * e * absorbed
        return w / w.sum()

    def mean_kev(self) -> float:
        """The detected signal's mean energy (keV)."""
        return float(self.weights() @ self.energies())
