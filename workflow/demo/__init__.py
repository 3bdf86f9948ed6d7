"""The demo: the whole workflow on the built-in phantom, stage by stage, and its report
(docs/layout.md)."""
