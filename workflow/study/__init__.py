"""The phantom accuracy study: its world, trials, Dask engine, statistics and report
(docs/layout.md)."""
