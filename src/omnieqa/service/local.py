"""`omnieqa serve` as a child process on 127.0.0.1 and a free port: for tests and benchmarks/serve.py."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (now)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalServer:
    """Starts `omnieqa serve --host 127.0.0.1 --port <free> *args`; `wait_ready` polls /healthz."""

    def __init__(self, *args: str, env: dict | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        omnieqa = Path(sys.executable).with_name("omnieqa")
        self.process = subprocess.Popen([str(omnieqa), "serve", "--host", "127.0.0.1", "--port", str(self.port),
                                         *args], env={**os.environ, **(env or {})},
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def wait_ready(self, timeout: float = 180.0) -> "LocalServer":
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"omnieqa serve exited with {self.process.returncode}: "
                                   f"{self.process.stderr.read().decode()[-2000:]}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"omnieqa serve did not answer /healthz within {timeout:.0f} s")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send `sig` (kill -9 by default) and reap the process."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
        self.process.wait(timeout=60)
