"""Live navigation's edge: the session loop, its OpenIGTLink links, the replay, the browser view,
the tracker simulator (docs/layout.md)."""
