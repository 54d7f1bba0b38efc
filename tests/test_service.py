"""`omnieqa serve` in process (FastAPI's TestClient): streamed frames, equality with the CLI, the consistency rule,
bad uploads, two clients at once, opening folders, and the token and path rules."""

from __future__ import annotations

import json
import os
import threading
from contextlib import contextmanager

import cv2
import numpy as np
import pytest

pytest.importorskip("fastapi", reason="the [serve] extra is not installed")
from fastapi.testclient import TestClient  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from chat_server import ChatServer, completion  # noqa: E402
from conftest import CountingModel  # noqa: E402
from omnieqa.answer import load_answerer  # noqa: E402
from omnieqa.cli import app as cli  # noqa: E402
from omnieqa.episode import load_episode  # noqa: E402
from omnieqa.store import write_temp  # noqa: E402
from omnieqa.models import load_model  # noqa: E402
from omnieqa.service import ServeConfig, Service, create_app  # noqa: E402
from omnieqa.service.store import EpisodeStore  # noqa: E402
from omnieqa.views import CandidateView, materialize  # noqa: E402
from service_helpers import frame_bytes, leave_orphans, upload, wait_encoded  # noqa: E402

QUESTION = "Where is the red sofa?"
POSE = "0 0 1 1.5  0 1 0 0  -1 0 0 -2  0 0 0 1"  # turned 90 degrees, at (1.5, 0, -2) m


@pytest.fixture(scope="module")
def model(tiny_blip2):
    return load_model(f"blip2:local:{tiny_blip2}", device="cpu")


@pytest.fixture
def serve(tmp_path, tiny_blip2, model):
    """serve(**config) -> a TestClient of a fresh service over tmp_path/cache (the encoder runs while open)."""

    @contextmanager
    def start(token=None, max_upload_bytes=32 << 20, answerer=None, **config):
        cfg = ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache", **config)
        service = Service(cfg, model=model, answerer=answerer)
        with TestClient(create_app(service, token, max_upload_bytes)) as client:
            client.service = service
            yield client

    return start


def _cli_json(*args) -> dict:
    result = CliRunner().invoke(cli, [*args, "--json", "-q"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_streamed_episode_selects_and_answers_as_the_cli(serve, tiny_blip2, tmp_path):
    frames = frame_bytes(5)
    with ChatServer([(200, completion("Next to the window."), 0)]) as chat, \
            serve(answerer=load_answerer("openai:test-vlm", base_url=chat.url)) as client:
        for i, data in enumerate(frames):
            reply = upload(client, "walk", data, timestamp=str(0.5 * i), pose=POSE if i == 3 else "")
            assert reply.status_code == 201 and reply.json()["index"] == i
        assert wait_encoded(client, "walk", 5)["frames_encoded"] == 5
        served = client.post("/episodes/walk/select", json={"question": QUESTION, "k": 3, "scores": True}).json()
        asked = client.post("/episodes/walk/ask", json={"question": QUESTION, "k": 3}).json()
        folder = client.service.stores["walk"].root
        # the same frames, through the command line, into a memory of its own
        args = [str(folder), QUESTION, "--model", f"blip2:local:{tiny_blip2}", "-k", "3", "--cache", str(tmp_path / "c2")]
        expected = _cli_json("select", *args, "--scores")
        expected_ask = _cli_json("ask", *args, "--answerer", "openai:test-vlm", "--base-url", chat.url)
        view = served["selected"][0]
        pixels = cv2.imdecode(np.frombuffer(client.get(view["image"]).content, np.uint8), cv2.IMREAD_COLOR)
        where = client.get(view["where"])
    assert served["frames"] == 5 and len(served["candidates"]) == 30
    assert [r["view"] for r in served["selected"]] == [r["view"] for r in expected["selected"]]
    assert served["fallback"] == expected["fallback"]
    np.testing.assert_allclose([c["probability"] for c in served["candidates"]],
                               [c["probability"] for c in expected["candidates"]], rtol=1e-5, atol=1e-6)
    assert asked["answer"] == expected_ask["answer"] == "Next to the window."
    assert [r["view"] for r in asked["selected"]] == [r["view"] for r in expected_ask["selected"]]
    # the view URL serves the view's pixels as `materialize` cuts them from the stored frame
    reference = materialize(load_episode(folder), [CandidateView.parse(view["view"])], 64)[0]
    np.testing.assert_array_equal(pixels[..., ::-1], reference)
    assert where.status_code == 200 and where.headers["content-type"] == "image/png"
    assert json.loads((folder / "000003.json").read_text())["timestamp"] == 1.5
    reopened = EpisodeStore.open(folder).frames  # as a restarted server reads them
    np.testing.assert_array_equal(reopened[3].pose.position, [1.5, 0.0, -2.0])
    assert reopened[3].pose.rotation[0, 2] == 1.0 and reopened[2].pose is None and reopened[1].timestamp == 0.5


def test_a_question_sees_every_frame_encoded_before_it(serve):
    """Questions asked while frames stream in: each reply's `frames` is at least the encoded count a GET saw just
    before the question was sent, its candidates are exactly those frames' views, and it never counts a frame that
    was not yet stored."""
    frames = frame_bytes(10)
    seen = []
    with serve(batch_frames=2) as client:
        upload(client, "live", frames[0])
        wait_encoded(client, "live", 1)
        done = threading.Event()

        def stream():
            for data in frames[1:]:
                assert upload(client, "live", data).status_code == 201
            done.set()

        writer = threading.Thread(target=stream)
        writer.start()
        for _ in range(200):  # bounded: the stream ends long before
            before = client.get("/episodes/live").json()
            reply = client.post("/episodes/live/select", json={"question": QUESTION, "k": 2, "scores": True}).json()
            after = client.get("/episodes/live").json()
            seen.append((before["frames_encoded"], reply, after["frames_stored"]))
            if done.is_set() and before["frames_encoded"] == len(frames):
                break
        writer.join()
    assert seen[-1][1]["frames"] == len(frames)
    assert len({reply["frames"] for _, reply, _ in seen}) >= 2, "questions were answered while frames streamed in"
    for encoded_before, reply, stored_after in seen:
        assert encoded_before <= reply["frames"] <= stored_after
        assert sorted({c["frame"] for c in reply["candidates"]}) == list(range(reply["frames"]))


def _listing(folder):
    return sorted((p.name, p.stat().st_size) for p in folder.iterdir()) if folder.exists() else []


def test_bad_uploads_get_a_4xx_and_change_nothing(serve):
    good = frame_bytes(1)[0]
    jpeg = frame_bytes(1, suffix=".jpg")[0]
    with serve(max_upload_bytes=len(good) + 4096) as client:
        assert upload(client, "ep", good).status_code == 201
        wait_encoded(client, "ep", 1)
        folder = client.service.stores["ep"].root
        before = (_listing(folder), client.get("/episodes/ep").json())
        wrong_size = frame_bytes(1, size=(128, 64))[0]
        cases = [
            (b"this is not an image", 422, "not an image"),
            (good[: len(good) // 2], 422, "truncated PNG"),
            (jpeg[: len(jpeg) * 2 // 3], 422, "truncated JPEG"),
            (good + b"\0" * 8192, 413, "over this server's upload limit"),
            (wrong_size, 422, "upload is 128x64 but the frames of episode ep are 256x128"),
        ]
        for data, status, message in cases:
            reply = upload(client, "ep", data)
            assert reply.status_code == status and message in reply.json()["error"], (message, reply.text)
        reply = upload(client, "ep", good, pose="1 2 3")
        assert reply.status_code == 422 and "pose: expected 16 finite numbers" in reply.json()["error"]
        reply = upload(client, "ep", good, timestamp="soon")
        assert reply.status_code == 422
        assert (_listing(folder), client.get("/episodes/ep").json()) == before
        assert upload(client, "fresh", b"GIF89a not really").status_code == 422
        assert client.get("/episodes/fresh").status_code == 404


def _tree(folder):
    return sorted((str(p.relative_to(folder)), p.stat().st_size if p.is_file() else None) for p in folder.rglob("*"))


def test_a_refused_upload_to_a_new_episode_writes_nothing(serve):
    """Every check runs before a new episode is created: a refused first frame leaves the cache as it was."""
    good = frame_bytes(1)[0]
    with serve() as client:
        cache = client.service.cache
        before = _tree(cache)
        for timestamp in ("nan", "inf", "-inf", "NaN"):
            reply = upload(client, "fresh", good, timestamp=timestamp)
            assert reply.status_code == 422, (timestamp, reply.text)
            assert "timestamp must be a finite number of seconds" in reply.json()["error"]
        assert upload(client, "fresh", good, pose="1 0 0 nan " * 4).status_code == 422
        assert upload(client, "fresh", good[:100]).status_code == 422
        assert _tree(cache) == before
        assert client.get("/episodes/fresh").status_code == 404
        assert client.get("/episodes").json() == []
        assert upload(client, "fresh", good, timestamp="2.5").status_code == 201  # the same frame, well formed


def test_a_starting_service_removes_what_killed_writers_left(tiny_blip2, model, tmp_path):
    """A server killed mid-write leaves a staged upload and a metadata file under temporary names; the next
    start removes them, and leaves a live writer's temporary file alone."""
    config = ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache")
    service = Service(config, model=model)
    frame = frame_bytes(1)[0]
    service.add_frame("ep", frame)
    orphans = leave_orphans(service.episodes_dir, "ep", frame)
    live = write_temp(service.episodes_dir, "upload", frame)  # this process is alive: its file is not an orphan
    restarted = Service(config, model=model)
    assert not any(p.exists() for p in orphans) and live.exists()
    assert len(restarted.stores["ep"].frames) == 1
    assert sorted(p.name for p in (service.episodes_dir / "ep").iterdir()) == ["000000.png", "episode.json"]


def test_two_clients_stream_two_episodes_at_once(serve):
    frames = {"a": frame_bytes(8)[:4], "b": frame_bytes(8)[4:]}
    replies = {"a": [], "b": []}
    with serve(batch_frames=3) as client:
        def stream(name):
            for data in frames[name]:
                replies[name].append(upload(client, name, data).json())

        threads = [threading.Thread(target=stream, args=(name,)) for name in frames]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        summaries = {name: wait_encoded(client, name, 4) for name in frames}
        roots = {name: client.service.stores[name].root for name in frames}
    for name in frames:
        assert [r["index"] for r in replies[name]] == [0, 1, 2, 3]
        assert summaries[name]["frames_stored"] == summaries[name]["frames_encoded"] == 4
        assert [(roots[name] / f"{i:06d}.png").read_bytes() for i in range(4)] == frames[name]


def test_opened_folder_with_poses(serve, tiny_blip2, tmp_path):
    data = tmp_path / "data" / "scene"
    data.mkdir(parents=True)
    for i, frame in enumerate(frame_bytes(3)):
        (data / f"{i:05d}-rgb.png").write_bytes(frame)
        (data / f"{i:05d}.txt").write_text("1 0 0 %d\n0 1 0 0\n0 0 1 0\n0 0 0 1\n" % i)
    with serve(data=(tmp_path / "data",)) as client:
        (tmp_path / "data" / "empty").mkdir()
        empty = client.post("/episodes/open", json={"path": str(tmp_path / "data" / "empty")})
        assert empty.status_code == 422 and "no frames found" in empty.json()["error"]
        assert not (client.service.episodes_dir / "empty").exists()
        opened = client.post("/episodes/open", json={"path": str(data)})
        assert opened.status_code == 201 and opened.json()["frames_stored"] == 3
        wait_encoded(client, "scene", 3)
        served = client.post("/episodes/scene/select", json={"question": QUESTION}).json()
        again = client.post("/episodes/open", json={"path": str(data)}).json()
        refused = upload(client, "scene", frame_bytes(1)[0])
    expected = _cli_json("select", str(data), QUESTION, "--model", f"blip2:local:{tiny_blip2}", "--cache",
                         str(tmp_path / "c2"))
    assert [r["view"] for r in served["selected"]] == [r["view"] for r in expected["selected"]]
    assert again["id"] == "scene" and again["frames_stored"] == 3
    assert refused.status_code == 409 and "opened from the folder" in refused.json()["error"]


def test_ids_and_paths_cannot_escape_the_cache(serve, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "0.png").write_bytes(frame_bytes(1)[0])
    with serve() as client:
        cache = client.service.cache
        os.symlink(outside, cache / "link")
        for bad in ("..", "a..b", ".hidden", "-x", "x" * 65, "a b"):
            reply = upload(client, bad, frame_bytes(1)[0])
            assert reply.status_code in (404, 422), bad
            if reply.status_code == 422:
                assert "is not allowed" in reply.json()["error"]
        assert client.get("/episodes/..%2F..%2Fetc").status_code in (404, 422)
        for path in (str(outside), "../outside", "link", "/etc"):
            reply = client.post("/episodes/open", json={"path": path})
            assert reply.status_code == 403 and "outside the folders this server may read" in reply.json()["error"]
        reply = client.post("/episodes/open", json={"path": str(outside), "id": "../evil"})
        assert reply.status_code == 403
        assert client.get("/page/../app.py").status_code == 404
    assert sorted(p.name for p in (cache / "service" / "episodes").iterdir()) == []
    assert sorted(p.name for p in outside.iterdir()) == ["0.png"]


def test_token_is_required_everywhere_but_healthz(serve):
    with serve(token="s3cret") as client:
        assert client.get("/healthz").status_code == 200
        for method, path in [("get", "/"), ("get", "/docs"), ("get", "/openapi.json"), ("get", "/episodes"),
                             ("get", "/info"), ("post", "/episodes/x/select")]:
            reply = getattr(client, method)(path)
            assert reply.status_code == 401 and "needs its token" in reply.json()["error"], path
        wrong = upload(client, "x", frame_bytes(1)[0])
        assert wrong.status_code == 401 and "x" not in client.service.stores
        bearer = {"Authorization": "Bearer s3cret"}
        assert client.get("/episodes", headers=bearer).json() == []
        assert client.get("/episodes", headers={"Authorization": "Bearer wrong"}).status_code == 401
        login = client.get("/?token=s3cret", follow_redirects=False)
        assert login.status_code == 303 and login.headers["location"] == "/"
        cookie = login.headers["set-cookie"].lower()
        assert "omnieqa_token=s3cret" in cookie and "httponly" in cookie and "samesite=strict" in cookie
        assert client.get("/info").status_code == 200  # the cookie it set now opens every route


def test_serve_refuses_a_public_address_without_a_token(tmp_path):
    result = CliRunner().invoke(cli, ["serve", "--host", "0.0.0.0", "--cache", str(tmp_path), "--model", "nope"])
    assert result.exit_code == 2 and "not a loopback address: a token is required" in result.output
    result = CliRunner().invoke(cli, ["serve", "--method", "nope", "--cache", str(tmp_path)])
    assert result.exit_code == 2 and "unknown method 'nope'" in result.output


def test_questions_before_any_frame_is_encoded_and_without_an_answerer(tiny_blip2, model, tmp_path):
    service = Service(ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache"), model=model)
    client = TestClient(create_app(service))  # not entered: no lifespan, so the encoder never runs
    assert upload(client, "ep", frame_bytes(1)[0]).status_code == 201
    reply = client.post("/episodes/ep/select", json={"question": QUESTION})
    assert reply.status_code == 409 and "has no encoded frame yet (1 stored)" in reply.json()["error"]
    service.encode_step()
    assert client.post("/episodes/ep/select", json={"question": QUESTION}).json()["frames"] == 1
    reply = client.post("/episodes/ep/ask", json={"question": QUESTION})
    assert reply.status_code == 409 and "without --answerer" in reply.json()["error"]
    reply = client.post("/episodes/ep/select", json={"question": "  "})
    assert reply.status_code == 422 and "question is empty" in reply.json()["error"]
    reply = client.post("/episodes/ep/select", json={"question": QUESTION, "method": "nope"})
    assert reply.status_code == 422 and "unknown method 'nope'" in reply.json()["error"]
    with ChatServer([(400, {"error": "bad request"}, 0)]) as chat:
        service.answerer = load_answerer("openai:test-vlm", base_url=chat.url)
        reply = client.post("/episodes/ep/ask", json={"question": QUESTION, "k": 1})
    assert reply.status_code == 502 and reply.json()["error"].startswith("the answerer failed")


def test_episodes_take_turns_at_the_encoder(tiny_blip2, model, tmp_path):
    service = Service(ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache", batch_frames=2),
                      model=model)
    client = TestClient(create_app(service))  # no lifespan: the test drives the encoder step by step
    frames = frame_bytes(7)
    for data in frames[:5]:
        upload(client, "busy", data)
    for data in frames[5:]:
        upload(client, "quiet", data)
    counts = []
    while service.encode_step():
        counts.append((service.stores["busy"].encoded, service.stores["quiet"].encoded))
    assert counts == [(2, 0), (2, 2), (4, 2), (5, 2)]


def test_refined_views_are_selected_and_served(serve):
    """A refining method through the service: the reply names each refined view and where it came from, and its
    URL serves the refined view's pixels, not a cube face's."""
    with serve() as client:
        for data in frame_bytes(3):
            assert upload(client, "walk", data).status_code == 201
        wait_encoded(client, "walk", 3)
        served = client.post("/episodes/walk/select", json={"question": QUESTION, "k": 2,
                                                            "method": "ours-refine"}).json()
        rows = served["selected"]
        assert len(rows) == 2 and all(r["refined_from"] and r["fov_deg"] == 120.0 for r in rows)
        pixels = [cv2.imdecode(np.frombuffer(client.get(r["image"]).content, np.uint8), cv2.IMREAD_COLOR)
                  for r in rows]
        episode = load_episode(client.service.stores["walk"].root)
    for row, image in zip(rows, pixels):
        reference = materialize(episode, [CandidateView.parse(row["view"])], 64)[0]
        np.testing.assert_array_equal(image[..., ::-1], reference)


def test_each_snapshot_extends_the_last_and_keeps_its_own_frames(tiny_blip2, model, tmp_path):
    """The encoder publishes the last snapshot's memory extended by the new frames only (each view encoded once),
    and every earlier snapshot still scores exactly its own frames, as a memory built from them alone does."""
    from omnieqa.memory import build_memory

    counting = CountingModel(model)
    service = Service(ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache", batch_frames=2),
                      model=counting)
    snapshots = []
    for data in frame_bytes(5):
        service.add_frame("grow", data)
        while service.encode_step():
            snapshots.append(service.stores["grow"].snapshot)
    assert [len(s.episode) for s in snapshots] == [1, 2, 3, 4, 5] and counting.encoded == 5 * 6
    for snapshot in snapshots:
        memory = snapshot.memory
        clean = build_memory(snapshot.episode, model, tmp_path / "clean", memory.settings, show_progress=False)
        assert memory.view_ids == clean.view_ids and snapshot.memory_bytes == clean.disk_bytes()
        np.testing.assert_array_equal(memory.score(QUESTION).probability, clean.score(QUESTION).probability)


def test_a_question_on_a_snapshot_the_pool_let_go_reads_no_frame_again(tiny_blip2, model, tmp_path, monkeypatch):
    from omnieqa.store.frames import FrameStore

    service = Service(ServeConfig(model=f"blip2:local:{tiny_blip2}", cache=tmp_path / "cache", open_memories=1),
                      model=model)
    for data in frame_bytes(3):
        service.add_frame("first", data)
    while service.encode_step():
        pass
    expected = service.select("first", QUESTION)[2]
    service.add_frame("second", frame_bytes(4)[3])
    while service.encode_step():  # the pool now holds the second episode's memory only
        pass
    reads = []
    for name in ("read", "map"):
        real = getattr(FrameStore, name)
        monkeypatch.setattr(FrameStore, name, lambda self, *a, real=real: reads.append(a) or real(self, *a))
    again = service.select("first", QUESTION)[2]
    assert reads == [] and again.selection == expected.selection
    np.testing.assert_array_equal(again.probability, expected.probability)
