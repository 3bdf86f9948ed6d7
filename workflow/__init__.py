"""The user's steps: the ``spine-nav`` command, the demo, the study, the live session.

Importing this package (the ``spine-nav`` entry point does, before numpy) tells OpenBLAS to let
its idle threads sleep almost at once (``OPENBLAS_THREAD_TIMEOUT=4``: 2**4 cycles of spinning,
its default 2**28) unless the user set it. The same threads do the same work, so results are
bit for bit the same; but on a shared or loaded machine each spinning thread took a core from
the demo's other processes: the post-operative check's least-squares fits (thousands of small
SVDs) took 95 CPU-s at load ~20, 38 CPU-s with it (``python -m benchmarks.demo_stages``).
Child processes inherit it.
"""

import os

os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
