"""The meshcat 3D review of a run: the scene and its views (docs/layout.md)."""
