"""`omnieqa serve` as a real process: a kill -9 loses no acknowledged frame, the restarted server encodes every
stored frame that was not encoded yet and removes what a killed writer left."""

from __future__ import annotations

import pytest

httpx = pytest.importorskip("httpx", reason="the [serve] extra is not installed")

from omnieqa.service.local import LocalServer  # noqa: E402
from service_helpers import frame_bytes, leave_orphans, wait_encoded  # noqa: E402


def test_kill_9_loses_no_acknowledged_frame_and_restart_resumes(tiny_blip2, tmp_path):
    args = ["--model", f"blip2:local:{tiny_blip2}", "--cache", str(tmp_path / "cache"), "--batch-frames", "1"]
    frames = frame_bytes(5)
    folder = tmp_path / "cache" / "service" / "episodes" / "robot"
    server = LocalServer(*args)
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.url, timeout=30) as client:
            acked = [client.post("/episodes/robot/frames", files={"image": ("f.png", data, "image/png")}).json()
                     for data in frames[:4]]
    finally:
        server.kill()
    assert [a["index"] for a in acked] == list(range(4))
    # every acknowledged frame is on disk, byte for byte
    assert [(folder / f"{i:06d}.png").read_bytes() for i in range(4)] == frames[:4]
    # as if one more frame had been acknowledged just before the kill, and a writer had been killed mid-write
    (folder / "000004.png").write_bytes(frames[4])
    orphans = leave_orphans(folder.parent, "robot", frames[4])

    server = LocalServer(*args)
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.url, timeout=30) as client:
            summary = wait_encoded(client, "robot", 5)
            reply = client.post("/episodes/robot/select", json={"question": "Where is the bed?", "scores": True})
    finally:
        server.kill()
    assert summary["frames_stored"] == summary["frames_encoded"] == 5 and summary["error"] is None
    assert reply.status_code == 200, reply.text
    assert reply.json()["frames"] == 5 and {c["frame"] for c in reply.json()["candidates"]} == set(range(5))
    assert not any(p.exists() for p in orphans)
