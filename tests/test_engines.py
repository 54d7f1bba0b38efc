"""Engines: the pipelined local ingest and Ray (ingest and evaluation) build the same memories and predictions,
survive a killed actor, and fail fast on a cluster nobody runs. One local Ray (2 CPUs, loopback only) serves all."""

from __future__ import annotations

import ctypes
import ipaddress
import json
import os
import shutil
import signal
import socket
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings as hsettings
from hypothesis import strategies as st
from safetensors import safe_open
from typer.testing import CliRunner

from chat_server import ChatServer, completion
from omnieqa.cli import app
from omnieqa.engines import default_batch_frames, plan_memories
from omnieqa.engines.local import LocalEngine
from omnieqa.engines.work import FramePlan, plan_chunks
from omnieqa.episode import Frame, load_episode
from omnieqa.evaluation.runs import PredictionLog, read_predictions, record_key
from omnieqa.images import read_image, write_image
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model

from conftest import SAMPLE_EPISODE

runner = CliRunner()
FACE = 32


@pytest.fixture(scope="session")
def ray_cluster():
    pytest.importorskip("ray")
    import ray

    from omnieqa.engines.ray_engine import connect

    # 127.0.0.1 only: the test below checks every Ray server's address. One GPU is declared (a logical resource,
    # there is none): --device cuda then takes a GPU user's path up to the point where CUDA is needed.
    connect(num_cpus=2, num_gpus=1)
    yield ray
    ray.shutdown()


def _listening(pids: set[int]) -> set[str]:
    """ip:port of every TCP socket these processes listen on (IPv4-mapped IPv6 addresses as IPv4)."""
    inodes = {}
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes[target[8:-1]] = pid
        except OSError:
            continue
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # LISTEN
                host, port = fields[1].split(":")
                raw = b"".join(bytes.fromhex(host[i:i + 8])[::-1] for i in range(0, width, 8))  # little-endian words
                ip = ipaddress.ip_address(raw)
                found.add(f"{getattr(ip, 'ipv4_mapped', None) or ip}:{int(port, 16)}")
    return found


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = set(), [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def test_local_ray_listens_on_loopback_only(ray_cluster):
    addresses = _listening(_descendants(os.getpid()) | {os.getpid()})
    assert addresses, "the Ray processes started here listen somewhere"
    assert all(ipaddress.ip_address(a.rsplit(":", 1)[0]).is_loopback for a in addresses), sorted(addresses)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """Two small equirectangular episodes under one root; they share one frame file's content."""
    root = tmp_path_factory.mktemp("episodes")
    photos = [read_image(p)[::4, ::4] for p in sorted(SAMPLE_EPISODE.glob("*.jpg"))]  # 256x128
    for e in range(2):
        for i in range(5):
            frame = photos[0] if i == 0 else np.roll(photos[(i + e) % 5], 37 * (i + 3 * e), axis=1)
            write_image(root / "site" / f"walk{e}" / f"{i:03d}.png", np.ascontiguousarray(frame))
    return root


def _frames(cache: Path) -> dict[str, tuple[dict, dict]]:
    """Every frame file of a cache: its tensors and metadata."""
    out = {}
    for path in sorted(cache.glob("*/frames/*.safetensors")):
        with safe_open(path, "pt") as f:
            out[path.name] = ({k: f.get_tensor(k) for k in f.keys()}, f.metadata())
    return out


def _same_frames(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[n][1] == b[n][1] and a[n][0].keys() == b[n][0].keys()
        and all(a[n][0][k].dtype == b[n][0][k].dtype and a[n][0][k].equal(b[n][0][k]) for k in a[n][0])
        for n in a)


def _manifests(cache: Path) -> dict[str, dict]:
    return {p.name: json.loads(p.read_text()) for p in sorted(cache.glob("*/episodes/*.json"))}


@hsettings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.integers(0, 6), max_size=9), min_size=1, max_size=4), st.integers(1, 4),
       st.lists(st.sampled_from("ab"), min_size=4, max_size=4))
def test_chunks_cover_every_missing_frame_once_in_order(todo_hashes, batch, keys):
    assert default_batch_frames("cpu") == default_batch_frames(None) == 8 and default_batch_frames("cuda:1") == 16
    plans = [FramePlan(None, None, "all", keys[i], Path("/x"),
                       [(Frame(j, Path(f"{i}/{j}")), f"h{h}") for j, h in enumerate(hashes)], ())
             for i, hashes in enumerate(todo_hashes)]
    chunks = plan_chunks(plans, batch)
    assert all(1 <= len(c.frames) <= batch for c in chunks)
    got = [(plans[c.plan].key, h) for c in chunks for h in c.hashes]
    expected = list(dict.fromkeys((p.key, h) for p in plans for _, h in p.todo))
    assert got == expected  # each (key, hash) once, first occurrence first
    for c in chunks:
        todo = dict((h, f) for f, h in reversed(plans[c.plan].todo))
        assert [todo[h] for h in c.hashes] == list(c.frames)


@pytest.mark.parametrize("candidates", ["cube", "views:y30p10f60,front,y-120p-20f110"])
def test_local_engine_memory_equals_serial_build(episodes, tiny_blip2, tmp_path, candidates):
    """Any layout: a narrower view makes both decode the frames at a larger size, the same for every view."""
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    folders = [episodes / "site" / "walk0", episodes / "site" / "walk1"]
    eps = [load_episode(f) for f in folders]
    settings = ProjectionSettings(candidates, FACE)
    for e in eps:
        build_memory(e, model, tmp_path / "serial", settings, show_progress=False)
    plans = plan_memories(eps, model, tmp_path / "piped", [settings] * 2)
    report = LocalEngine(model, batch_frames=8, workers=2, prefetch=1).encode(plans)
    assert report.frames == 9 and report.chunks == 2  # the shared frame is encoded once
    assert set(report.stages) >= {"decode", "project", "encode", "write"}
    assert all(not p.todo for p in plan_memories(eps, model, tmp_path / "piped", [settings] * 2))
    assert _same_frames(_frames(tmp_path / "piped"), _frames(tmp_path / "serial"))


def _ingest_args(folders, out, cache, spec, *extra):
    return ["ingest", *map(str, folders), "--out", str(out), "--cache", str(cache), "--model", spec,
            "--face-size", str(FACE), "--device", "cpu", "-q", *extra]


def test_ray_ingest_of_many_episodes_equals_local(ray_cluster, episodes, tiny_blip2, tmp_path, monkeypatch):
    import omnieqa.models

    spec = f"blip2:local:{tiny_blip2}"
    local = runner.invoke(app, _ingest_args([], tmp_path / "out_local", tmp_path / "local", spec,
                                            "--episodes-root", str(episodes)))
    assert local.exit_code == 0, local.output
    assert "encoded 9 frames" in local.output and "local engine" in local.output

    def no_model_here(*args, **kwargs):
        raise AssertionError("the Ray driver loads no model: the cluster describes it")

    monkeypatch.setattr(omnieqa.models, "load_model", no_model_here)
    on_ray = runner.invoke(app, _ingest_args([episodes / "site" / "walk0", episodes / "site" / "walk1"],
                                             tmp_path / "out_ray", tmp_path / "ray", spec, "--engine", "ray",
                                             "--actors", "2"))
    assert on_ray.exit_code == 0, on_ray.output
    assert "encoded 9 frames" in on_ray.output and "ray engine" in on_ray.output
    assert _same_frames(_frames(tmp_path / "ray"), _frames(tmp_path / "local"))
    assert len(_frames(tmp_path / "ray")) == 9
    strip = lambda m: {k: v for k, v in m.items() if k != "frames"} | {  # noqa: E731
        "hashes": [f["hash"] for f in m["frames"]]}
    assert {k: strip(m) for k, m in _manifests(tmp_path / "ray").items()} == \
        {k: strip(m) for k, m in _manifests(tmp_path / "local").items()}
    for walk in ("walk0", "walk1"):  # --episodes-root names outputs by path, explicit folders by name
        summary = json.loads((tmp_path / "out_local" / "site" / walk / "ingest.json").read_text())
        assert summary["frames"] == 5 and summary["memory_key"] and summary["view_ids"][0] == "000000/front"
        assert summary["engine"]["name"] == "LocalEngine" and summary["engine"]["frames_encoded"] == 9
        assert (tmp_path / "out_ray" / walk / "contact_sheet.png").is_file()
    again = runner.invoke(app, _ingest_args([episodes / "site" / "walk0"], tmp_path / "out_again",
                                            tmp_path / "ray", spec, "--engine", "ray"))
    assert again.exit_code == 0 and "encoded 0 frames" in again.output, again.output
    assert (tmp_path / "out_again" / "ingest.json").is_file()  # one episode: outputs in --out itself


def test_ray_plans_memories_for_the_device_its_actors_encode_on(ray_cluster, episodes, tiny_blip2, tmp_path,
                                                                  monkeypatch):
    from omnieqa.engines import EngineError
    from omnieqa.engines.ray_engine import RayEngine
    from omnieqa.errors import ParameterError

    spec = f"blip2:local:{tiny_blip2}"
    eps = [load_episode(episodes / "site" / "walk0")]
    settings = [ProjectionSettings("cube", FACE)]
    card = RayEngine(spec, "cpu").describe_model()  # loaded in a task on the cluster, as the actors load it
    here = load_model(spec, device="cpu")
    assert card.describe() == here.describe() and card.feature_keys == here.feature_keys
    cpu_key = plan_memories(eps, here, tmp_path / "here", settings)[0].key
    assert plan_memories(eps, card, tmp_path / "card", settings)[0].key == cpu_key

    # What the same checkpoint describes on a GPU (fp16 vision encoder, cuda): another memory, which actors
    # encoding on the CPU refuse to fill instead of storing CPU features under its key.
    on_gpu = replace(card, description={**card.description, "device": "cuda", "dtype": "float16"})
    plans = plan_memories(eps, on_gpu, tmp_path / "gpu", settings)
    assert plans[0].key != cpu_key
    with pytest.raises(EngineError, match=rf"\(float32 on cpu\) has memory key {cpu_key}, the plan's is "
                                          rf"{plans[0].key}"):
        RayEngine(spec, "cpu").encode(plans)
    assert not list((tmp_path / "gpu").glob("*/frames/*"))

    # --device cuda: the cluster's GPU (here a declared one) is asked for; the task loading the model there
    # finds no CUDA, and that error reaches the CLI as one line, before any frame is encoded.
    result = runner.invoke(app, _ingest_args([episodes / "site" / "walk0"], tmp_path / "o", tmp_path / "cuda",
                                             spec, "--engine", "ray") + ["--device", "cuda"])
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "device 'cuda'" in result.output and not (tmp_path / "cuda").exists()
    with pytest.raises(ParameterError, match="cuda:1.*one GPU"):
        RayEngine(spec, "cuda:1").resolve_device()
    assert RayEngine(spec).resolve_device() == "cuda"  # the default: cuda where the cluster has GPUs
    monkeypatch.setattr(ray_cluster, "cluster_resources", lambda: {"CPU": 2.0, "memory": 1e9})
    assert RayEngine(spec).resolve_device() == "cpu"
    with pytest.raises(EngineError, match=r"'cuda': the Ray cluster has no GPU \(its resources: CPU 2\)"):
        RayEngine(spec, "cuda").describe_model()


def test_ray_ingest_reports_a_corrupt_frame_in_one_line_and_keeps_the_work_done(ray_cluster, episodes, tiny_blip2,
                                                                                   tmp_path):
    """Run as a user runs it (its own process, joining the tests' cluster), so that everything Ray prints to
    the terminal is seen: the error alone, no Ray Data INFO lines or bars, no Ray traceback."""
    import subprocess
    import sys

    spec = f"blip2:local:{tiny_blip2}"
    site = tmp_path / "site"
    shutil.copytree(episodes / "site", site)
    bad = site / "walk1" / "004.png"
    bad.write_bytes(bad.read_bytes()[:3000])
    folders = [site / "walk0", site / "walk1"]
    cache = tmp_path / "cache"
    args = _ingest_args(folders, tmp_path / "out", cache, spec, "--engine", "ray", "--ray-address",
                        ray_cluster.get_runtime_context().gcs_address)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}  # set by connect
    failed = subprocess.run([sys.executable, "-m", "omnieqa.cli", *args], capture_output=True, text=True, env=env)
    assert failed.returncode == 2, failed.stderr
    # Ray core's own notice that Ray Data's actors take their arguments from the object store is its C++
    # logger's, on every run; any other line is ours: the one-line error.
    ours = [line for line in failed.stderr.splitlines() if not ("core_worker.cc" in line and "max_restarts" in line)]
    assert ours == [f"error: {bad}: truncated PNG (3000 bytes, no IEND chunk at the end)"], failed.stderr
    assert " INFO " not in failed.stderr and "Traceback" not in failed.stderr and failed.stdout == ""

    reference = tmp_path / "reference"
    model = load_model(spec, device="cpu")
    eps = [load_episode(f) for f in folders]
    shutil.copy(episodes / "site" / "walk1" / "004.png", bad)
    LocalEngine(model).encode(plan_memories(eps, model, reference, [ProjectionSettings("cube", FACE)] * 2))
    kept = _frames(cache)  # whatever the failed run finished is complete and stays
    assert not list(cache.glob("*/frames/.*.tmp"))
    assert _same_frames(kept, {name: frame for name, frame in _frames(reference).items() if name in kept})
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and f"encoded {9 - len(kept)} frames" in again.output, again.output
    assert _same_frames(_frames(cache), _frames(reference))


def _worker_pids(name: str) -> set[int]:
    """Processes of this test's Ray whose title Ray set to `ray::<name>...` (its actors)."""
    found = set()
    for pid in _descendants(os.getpid()):
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(f"ray::{name}".encode()):
                found.add(pid)
        except OSError:
            continue
    return found


def _kill_actors(name: str) -> set[int]:
    """SIGKILL every actor process called `name`; returns their pids."""
    pids = _worker_pids(name)
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    return pids


_IN_MOVED_TO = 0x80  # <sys/inotify.h>: a file was renamed into the watched folder


def _kill_at_first_file(folder: Path, name: str) -> dict:
    """In a thread: once a file is renamed into `folder` (as atomic_write puts each result in place), SIGKILL every
    actor process called `name`. The thread blocks in read() on an inotify descriptor, so it wakes at the rename
    itself, however loaded the machine; the returned dict gets the pids and the files there at the kill."""
    libc = ctypes.CDLL(None, use_errno=True)
    folder.mkdir(parents=True, exist_ok=True)
    fd = libc.inotify_init1(os.O_CLOEXEC)
    assert fd >= 0 and libc.inotify_add_watch(fd, os.fsencode(folder), _IN_MOVED_TO) >= 0, ctypes.get_errno()
    seen: dict = {}

    def watch():
        os.read(fd, 4096)
        seen["pids"] = _kill_actors(name)
        seen["at"] = len([p for p in folder.iterdir() if not p.name.startswith(".")])
        os.close(fd)

    seen["thread"] = threading.Thread(target=watch, daemon=True)
    seen["thread"].start()
    return seen


def test_ray_ingest_redoes_the_work_of_a_killed_actor(ray_cluster, episodes, tiny_blip2, tmp_path):
    from omnieqa.engines.ray_engine import RayEngine

    spec = f"blip2:local:{tiny_blip2}"
    model = load_model(spec, device="cpu")
    eps = [load_episode(episodes / "site" / w) for w in ("walk0", "walk1")]
    settings = [ProjectionSettings("cube", FACE)] * 2
    # Chunks of 3 frames: the kill at the first file is mid-run (6 frames are still two chunks away), and Ray Data
    # reads 3 chunks at once, not 9 (each read beyond the workers Ray keeps starts a process that imports torch).
    LocalEngine(model, batch_frames=3).encode(plan_memories(eps, model, tmp_path / "reference", settings))
    cache = tmp_path / "killed"
    plans = plan_memories(eps, model, cache, settings)
    assert len({p.key for p in plans}) == 1
    seen = _kill_at_first_file(cache / plans[0].key / "frames", "MapWorker")
    report = RayEngine(spec, "cpu", batch_frames=3, actors=1).encode(plans)
    seen["thread"].join()
    assert seen["pids"] and 1 <= seen["at"] < 9, seen  # killed mid-run
    assert report.frames == 9 and len(list(cache.glob("*/frames/*.safetensors"))) == 9
    assert not list(cache.glob("*/frames/.*.tmp"))
    assert _same_frames(_frames(cache), _frames(tmp_path / "reference"))


@pytest.fixture(scope="module")
def openeqa(episodes, tmp_path_factory):
    """Three OpenEQA-layout episodes with poses and two questions each."""
    root = tmp_path_factory.mktemp("openeqa_engines")
    records = []
    for e, name in enumerate(["000-hm3d-A", "001-hm3d-B", "002-hm3d-C"]):
        folder = root / "frames" / "hm3d-v0" / name
        for i, src in enumerate(sorted((episodes / "site" / f"walk{e % 2}").glob("*.png"))):
            image = read_image(src)
            write_image(folder / f"{i:05d}-rgb.png", np.ascontiguousarray(np.roll(image, 11 * e, axis=1)))
            pose = np.eye(4)
            pose[0, 3] = 0.5 * (i // 2)
            np.savetxt(folder / f"{i:05d}.txt", pose)
        for j, thing in enumerate(["sofa", "bed"]):
            records.append({"question": f"Where is the {thing}?", "answer": "here", "category": "object recognition",
                            "question_id": f"q{e}{j}", "episode_history": f"hm3d-v0/{name}"})
    (root / "questions.json").write_text(json.dumps(records))
    return root


def _eval_args(openeqa, tiny_blip2, url, out, *extra):
    return ["eval", "run", "--frames-root", str(openeqa / "frames"), "--questions", str(openeqa / "questions.json"),
            "--answerer", "openai:test-vlm", "--base-url", url, "--out", str(out), "--k", "1,2",
            "--setting", "original", "--setting", "no-rotation", "--cache", str(openeqa / "cache"),
            "--device", "cpu", "-q", "--method", f"ours:model=blip2:local:{tiny_blip2},face_size={FACE}",
            "--method", f"rag-blip-cube:model=blip2:local:{tiny_blip2},face_size={FACE}", *extra]


def _comparable(path):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in read_predictions([path])]


def test_eval_on_ray_equals_local_and_survives_killed_actors(ray_cluster, openeqa, tiny_blip2, tmp_path,
                                                              monkeypatch):
    with ChatServer([(200, completion("by the wall"), 0)]) as server:
        local = runner.invoke(app, _eval_args(openeqa, tiny_blip2, server.url, tmp_path / "local.jsonl"))
        assert local.exit_code == 0, local.output
        reference = _comparable(tmp_path / "local.jsonl")
        assert len(reference) == 3 * 2 * 2 * 2 * 2  # episodes x questions x methods x K x settings
        # on two actors, both killed as the first prediction is written: the same records, in the same order
        out = tmp_path / "killed.jsonl"
        seen, append = {}, PredictionLog.append

        def append_then_kill(log, record):
            append(log, record)
            if not seen:
                seen["at"] = len(log.keys)
                seen["pids"] = _kill_actors("_ThreadedWorker")

        monkeypatch.setattr(PredictionLog, "append", append_then_kill)
        killed = runner.invoke(app, _eval_args(openeqa, tiny_blip2, server.url, out, "--engine", "ray",
                                               "--actors", "2"))
        monkeypatch.undo()
        assert killed.exit_code == 0, killed.output
        assert seen["pids"] and seen["at"] == 1, seen
        assert _comparable(out) == reference
        keys = [record_key(r) for r in read_predictions([out])]
        assert len(keys) == len(set(keys))
        resumed = runner.invoke(app, _eval_args(openeqa, tiny_blip2, server.url, out, "--engine", "ray",
                                                "--shard", "0/1"))
        assert resumed.exit_code == 0 and f"0 predictions written, {len(reference)} already done" in resumed.output

        # --device cuda: the actors ask the cluster's (declared) GPU and find no CUDA as they load the models;
        # that is the one-line error, raised by the actor's first call
        on_gpu = runner.invoke(app, _eval_args(openeqa, tiny_blip2, server.url, tmp_path / "gpu.jsonl", "--engine",
                                               "ray") + ["--device", "cuda"])
        assert on_gpu.exit_code == 2 and on_gpu.output.count("\n") == 1, on_gpu.output
        gpu = tmp_path / "gpu.jsonl"
        assert "device 'cuda'" in on_gpu.output and not (gpu.exists() and gpu.read_text().strip())


def test_project_errors_come_out_of_ray_as_themselves_and_ray_data_keeps_its_warnings(ray_cluster):
    import logging

    from omnieqa.engines.ray_engine import quiet_ray_data, user_error
    from omnieqa.errors import ImageError
    from ray.exceptions import RayTaskError

    @ray_cluster.remote(num_cpus=0.25)
    def fails(error):
        raise error

    with pytest.raises(RayTaskError) as bug:
        ray_cluster.get(fails.remote(KeyError("a bug")))
    assert user_error(bug.value) is None and "in fails" in str(bug.value)  # a bug keeps the remote traceback
    with pytest.raises(RayTaskError) as bad:
        ray_cluster.get(fails.remote(ImageError("/x/0001.png", "corrupt JPEG data")))
    found = user_error(bad.value)
    assert type(found) is ImageError and str(found) == "/x/0001.png: corrupt JPEG data" and found.problem

    quiet_ray_data()
    console = next(h for h in logging.getLogger("ray.data").handlers if h.name == "console")

    def shown(name, level, message):
        record = logging.LogRecord(name, level, __file__, 1, message, None, None)
        return record.levelno >= console.level and console.filter(record)

    assert not shown("ray.data._internal.execution.streaming_executor", logging.INFO, "Starting execution")
    assert not shown("ray.data._internal.progress", logging.WARNING, "Progress bars disabled")
    assert shown("ray.data._internal.execution.streaming_executor", logging.WARNING, "cluster too small")
    assert shown("ray.data.exceptions", logging.ERROR, "internal error")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_cluster_and_misused_options_are_one_line_errors(episodes, tmp_path):
    address = f"127.0.0.1:{_free_port()}"
    result = runner.invoke(app, ["ingest", str(episodes / "site" / "walk0"), "--out", str(tmp_path), "--model",
                                 "lite", "--engine", "ray", "--ray-address", address])
    assert result.exit_code == 2 and f"--ray-address {address}: no Ray cluster answers there" in result.output
    assert len(result.output.strip().splitlines()) == 1
    from omnieqa.evaluation.openeqa import load_questions

    (tmp_path / load_questions("hm3d")[0].episode_history).mkdir(parents=True)  # a run with work to do
    result = runner.invoke(app, ["eval", "run", "--frames-root", str(tmp_path), "--answerer", "blind:openai:x", "--out",
                                 str(tmp_path / "p.jsonl"), "--engine", "ray", "--ray-address", address])
    assert result.exit_code == 2 and "no Ray cluster answers there" in result.output
    result = runner.invoke(app, ["ingest", str(episodes / "site" / "walk0"), "--ray-address", address])
    assert result.exit_code == 2 and "only with --engine ray" in result.output
    result = runner.invoke(app, ["ingest", str(episodes / "site" / "walk0"), "--engine", "spark"])
    assert result.exit_code == 2 and "--engine must be one of local, ray, not 'spark'" in result.output
    twins = tmp_path / "twins"
    for side in ("a", "b"):
        shutil.copytree(episodes / "site" / "walk0", twins / side / "walk")
    result = runner.invoke(app, ["ingest", str(twins / "a" / "walk"), str(twins / "b" / "walk"), "--out",
                                 str(tmp_path / "o")])
    assert result.exit_code == 2 and "would both write to" in result.output


def test_local_engine_decodes_a_bounded_number_of_chunks_ahead(episodes, tiny_blip2, tmp_path, monkeypatch):
    import omnieqa.engines.local as local

    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    eps = [load_episode(episodes / "site" / w) for w in ("walk0", "walk1")]
    events, lock = [], threading.Lock()
    real_prepare, real_encode = local.prepare, local.encode_chunk

    def prepare(*args):
        out = real_prepare(*args)
        with lock:
            events.append(+1)
        return out

    def encode_chunk(model_, prepared, *args):
        with lock:
            events.extend([-1] * len(prepared))
        return real_encode(model_, prepared, *args)

    monkeypatch.setattr(local, "prepare", prepare)
    monkeypatch.setattr(local, "encode_chunk", encode_chunk)
    plans = plan_memories(eps, model, tmp_path, [ProjectionSettings("cube", FACE)] * 2)
    LocalEngine(model, batch_frames=1, workers=2, prefetch=2).encode(plans)
    ahead = np.cumsum(events)
    assert events.count(-1) == 9 and ahead[-1] == 0
    assert ahead.max() <= 3 and ahead.max() >= 2  # the chunk being encoded and two decoded ahead, never more


class _Scaled:
    """A worker that is not the evaluation's: what `WorkerJob` builds, counting how many were built."""

    built = 0

    def __init__(self, factor: int):
        _Scaled.built += 1
        self.factor = factor

    def run(self, group: int) -> int:
        return self.factor * group


def test_the_local_engine_runs_the_worker_it_is_handed_built_once():
    """The engines know no worker of their own: `run_groups` builds the one its `WorkerJob` names, once, and
    yields each group's result in order (the evaluation hands in its EpisodeWorker the same way)."""
    from omnieqa.engines import WorkerJob

    _Scaled.built = 0
    assert list(LocalEngine().run_groups(WorkerJob(_Scaled, 3), [1, 2, 5])) == [3, 6, 15]
    assert _Scaled.built == 1
