"""Frames and servers for the service tests: small equirectangular PNGs cut from the sample episode's photos."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import cv2
import numpy as np

from conftest import SAMPLE_EPISODE
from omnieqa.images import read_image

SIZE = (256, 128)


def frame_bytes(n: int, size: tuple[int, int] = SIZE, suffix: str = ".png") -> list[bytes]:
    """n distinct 2:1 frames (the sample photos, turned a little further about the vertical axis each time)."""
    photos = [cv2.resize(read_image(p), size, interpolation=cv2.INTER_AREA)
              for p in sorted(SAMPLE_EPISODE.glob("*.jpg"))]
    out = []
    for i in range(n):
        image = np.roll(photos[i % len(photos)], 7 * (i // len(photos)), axis=1)
        ok, data = cv2.imencode(suffix, np.ascontiguousarray(image[..., ::-1]))
        assert ok
        out.append(data.tobytes())
    return out


def upload(client, episode: str, data: bytes, **form):
    return client.post(f"/episodes/{episode}/frames", files={"image": ("frame.png", data, "image/png")}, data=form)


# A server process killed mid-write, as kill -9 leaves it: it stages an upload (fsynced under its temporary name),
# then dies in the rename of a frame's metadata file, so both temporary files stay behind, named after it.
_KILLED_WRITER = """import os, sys
from pathlib import Path
from omnieqa.service import store
episodes, episode = Path(sys.argv[1]), sys.argv[2]
store.Upload.stage(episodes, sys.stdin.buffer.read())
os.replace = lambda a, b: os._exit(9)
store.atomic_write(episodes / episode / "000099.json", b"{}")
"""


def leave_orphans(episodes_dir, episode: str, frame: bytes) -> list:
    """The temporary files a server writing `frame` into `episode` leaves when it is killed mid-write; asserts the
    writer died where it should."""
    before = set(episodes_dir.glob(".*.tmp")) | set((episodes_dir / episode).glob(".*.tmp"))
    died = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(episodes_dir), episode], input=frame)
    assert died.returncode == 9
    left = (set(episodes_dir.glob(".*.tmp")) | set((episodes_dir / episode).glob(".*.tmp"))) - before
    assert len(left) == 2, left
    return sorted(left)


def wait_encoded(client, episode: str, n: int) -> dict:
    """GET the episode until n frames are encoded or the service reports an error. The HTTP API is all that a
    client sees of the encoder, so this asks again, but with no deadline: a slow machine makes it slower, not red."""
    while True:
        summary = client.get(f"/episodes/{episode}").json()
        if summary["frames_encoded"] >= n or summary.get("error"):
            return summary
        time.sleep(0.05)


class ThreadServer:
    """A uvicorn server over an app in a thread of this process, on 127.0.0.1 and a random free port. Its socket
    listens from the start: a request sent before uvicorn serves waits in the socket's backlog (nothing to poll)."""

    def __init__(self, app):
        import threading

        import uvicorn

        self.socket = socket.create_server(("127.0.0.1", 0))
        self.port = self.socket.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.socket]}, daemon=True)

    def __enter__(self) -> "ThreadServer":
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join()
        self.socket.close()
