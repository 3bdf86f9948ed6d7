"""Whose images these are: a shot declares the patient it was taken of (a C-arm writes its
DICOM PatientID; ``spine-nav carm`` the CT's), a DICOM CT declares its own; the two must agree
before one is registered or measured against the other."""

from __future__ import annotations

from common.errors import InputError


def check_same_patient(ct_patient: str | None, shot_patient: str | None, source: str) -> None:
    """Refuse a shot (``source``) that declares another patient than its CT. Either identity
    unknown (None: a NIfTI CT, a shot without one) leaves the check to the images (the
    registration's and the post-operative check's similarity bounds)."""
    if ct_patient is None or shot_patient is None:
        return
    if ct_patient.strip() != shot_patient.strip():
        raise InputError(
            source,
            "patient",
            f"a shot of the CT's patient ({ct_patient.strip()})",
            f"{shot_patient.strip()} (a shot of another patient)",
        )
