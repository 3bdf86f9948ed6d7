"""A meshcat server that listens on 127.0.0.1 only.

meshcat 0.3.2's ``ZMQWebSocketBridge`` calls ``app.listen(port)`` without an address, which
binds every interface (0.0.0.0:7000) although it prints 127.0.0.1: a surgical workstation must
not expose its viewer to the hospital network. This module wraps the bridge's tornado app so
that ``listen`` binds the loopback address, and prints the same ``zmq_url=`` / ``web_url=``
lines as meshcat's own server so the standard client can connect to it. It runs in its own
session (a Ctrl-C in the terminal reaches the command, which stops it cleanly) and watches
its parent (:func:`common.processes.die_with_parent`): killed with the command, by any
signal, it stops too instead of listening on.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import warnings
from dataclasses import dataclass

from common.processes import die_with_parent

LOOPBACK = "127.0.0.1"


def main() -> None:
    if len(sys.argv) > 1:  # the parent's pid: this server ends with it, by any signal
        die_with_parent(int(sys.argv[1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # zmq.eventloop.ioloop
        from meshcat.servers.zmqserver import ZMQWebSocketBridge

    class LoopbackBridge(ZMQWebSocketBridge):
        def make_app(self):
            app = super().make_app()
            listen = app.listen
            app.listen = lambda port, **kwargs: listen(port, address=LOOPBACK, **kwargs)
            return app

    bridge = LoopbackBridge(host=LOOPBACK)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        bridge.run()


@dataclass
class LocalServer:
    """A running loopback meshcat server (a child process in its own session)."""

    process: subprocess.Popen
    zmq_url: str
    web_url: str

    def stop(self) -> None:
        """Stop the server and wait for it (by pid; it runs in its own session)."""
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()
        for stream in (self.process.stdout, self.process.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_server(timeout_s: float = 20.0) -> LocalServer:
    """Start the loopback server and read its URLs."""
    import time

    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "workflow.meshcat_server", str(os.getpid())],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    urls: dict[str, str] = {}
    deadline = time.monotonic() + timeout_s
    while len(urls) < 2:
        line = proc.stdout.readline().decode().strip()
        match = re.match(r"(zmq_url|web_url)=(\S+)", line)
        if match:
            urls[match.group(1)] = match.group(2)
        if proc.poll() is not None or time.monotonic() > deadline:
            err = proc.stderr.read().decode()[-300:]
            proc.kill()
            raise RuntimeError(f"meshcat server did not start: {err}")
    return LocalServer(proc, urls["zmq_url"], urls["web_url"])


if __name__ == "__main__":
    main()
