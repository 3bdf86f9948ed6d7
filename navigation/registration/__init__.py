"""Registration: paired points and their accuracy (FLE, TRE), rigid fits, marker triangulation and
tracking, tool calibration (docs/layout.md)."""
