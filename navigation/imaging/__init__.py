"""Imaging: the C-arm's geometry and its calibration, DRRs, 2D/3D registration, the post-operative
check (docs/layout.md)."""
