"""Long steps show a progress bar on a terminal and stay quiet in pipes (tqdm, disable=None)."""

from __future__ import annotations

import io
import os
import pty
import select

from workflow.cli.options import progress_bar


def test_a_progress_bar_writes_nothing_into_a_pipe():
    pipe = io.StringIO()  # not a terminal
    update, close = progress_bar(3, "screws fitted", pipe)
    for k in range(4):
        update(k, 3)
    close()
    assert pipe.getvalue() == ""


def test_a_progress_bar_draws_on_a_terminal():
    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as terminal:
            update, close = progress_bar(2, "screws fitted", terminal)
            update(1, 2)
            update(2, 2)
            close()
        ready, _, _ = select.select([master], [], [], 30.0)  # written before the select
        drawn = os.read(master, 65536).decode() if ready else ""
    finally:
        os.close(master)
        os.close(slave)
    assert "screws fitted" in drawn and "/2" in drawn
