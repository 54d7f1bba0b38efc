"""The episodic memory: built once, served from disk, updated minimally, rebuilt when it must be: a changed frame
(even one rewritten with its size and mtime restored), model, adapter, setting or dtype gives new features."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import CountingModel
from omnieqa.episode import load_episode
from omnieqa.images import read_image, write_image
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.store.frames import FrameStore
from omnieqa.models import load_model
from omnieqa.views import candidate_views, materialize

QUESTIONS = ["where is the bed", "is there a tv in the room"]
SMALL = ProjectionSettings(face_size=48)


@pytest.fixture(scope="module")
def blip2(tiny_blip2):
    return load_model(f"blip2:local:{tiny_blip2}", device="cpu")


@pytest.fixture
def episode_dir(sample_episode_dir, tmp_path):
    return shutil.copytree(sample_episode_dir, tmp_path / "episode")


def _direct_scores(model, episode, settings):
    """Scores computed with no memory at all: materialise every view, encode, score."""
    views = materialize(episode, candidate_views(episode), settings.face_size)
    return model.score(model.encode(views), QUESTIONS)


def test_memory_scores_equal_scoring_without_memory(blip2, episode_dir, tmp_path):
    episode = load_episode(episode_dir)
    memory = build_memory(episode, blip2, tmp_path / "cache", SMALL, show_progress=False)
    assert memory.view_ids[:2] == ["000000/front", "000000/right"] and len(memory.views) == 30
    reference = _direct_scores(blip2, episode, SMALL)
    reopened = build_memory(episode, CountingModel(blip2), tmp_path / "cache", SMALL, show_progress=False)
    got = reopened.score(QUESTIONS)
    np.testing.assert_allclose(got.score, reference.score, atol=1e-6)
    np.testing.assert_allclose(got.probability, reference.probability, atol=1e-6)
    assert reopened.model.encoded == 0, "a complete memory must not encode anything"
    emb = reopened.embeddings()
    assert emb.shape == (30, 32)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-6)


def test_changed_and_added_frames_encode_only_themselves(blip2, episode_dir, tmp_path):
    cache = tmp_path / "cache"
    build_memory(load_episode(episode_dir), blip2, cache, SMALL, show_progress=False)
    image = read_image(episode_dir / "02_bedroom_suite.jpg")
    write_image(episode_dir / "02_bedroom_suite.jpg", np.ascontiguousarray(image[:, ::-1]))  # a changed frame
    counting = CountingModel(blip2)
    memory = build_memory(load_episode(episode_dir), counting, cache, SMALL, show_progress=False)
    assert counting.encoded == 6
    np.testing.assert_allclose(memory.score(QUESTIONS).score,
                               _direct_scores(blip2, memory.episode, SMALL).score, atol=1e-6)
    shutil.copy(episode_dir / "01_bedroom.jpg", episode_dir / "05_more.jpg")  # an added (duplicate) frame
    write_image(episode_dir / "06_new.png", image)
    counting = CountingModel(blip2)
    memory = build_memory(load_episode(episode_dir), counting, cache, SMALL, show_progress=False)
    assert counting.encoded == 6, "the copy shares its content hash; only the new frame encodes"
    assert len(memory.views) == 42


def test_a_warm_build_writes_no_record_and_a_changed_frame_rewrites_the_manifest(blip2, episode_dir, tmp_path,
                                                                                 monkeypatch):
    import time
    from types import SimpleNamespace

    from omnieqa.store import hashes

    cache = tmp_path / "cache"
    with monkeypatch.context() as patch:  # hashed "10 s after" the frames were written: trusted from now on
        patch.setattr(hashes, "time", SimpleNamespace(time_ns=lambda: time.time_ns() + 10**10))
        build_memory(load_episode(episode_dir), blip2, cache, SMALL, show_progress=False)
    records = [next(cache.glob("*/settings.json")), next(cache.glob("*/episodes/*.json"))]
    before = [os.stat(r).st_ino for r in records]
    build_memory(load_episode(episode_dir), blip2, cache, SMALL, show_progress=False)
    assert [os.stat(r).st_ino for r in records] == before, "atomic writes replace the file: none happened"
    image = read_image(episode_dir / "01_bedroom.jpg")
    write_image(episode_dir / "01_bedroom.jpg", np.ascontiguousarray(image[::-1]))
    memory = build_memory(load_episode(episode_dir), blip2, cache, SMALL, show_progress=False)
    assert os.stat(records[0]).st_ino == before[0] and os.stat(records[1]).st_ino != before[1]
    assert json.loads(records[1].read_text())["frames"][0]["hash"] == memory.frame_hashes[0]


@pytest.mark.parametrize("change", ["face size", "adapter", "model", "keep"])
def test_other_settings_rebuild(blip2, tiny_blip2, tiny_clip, episode_dir, tmp_path, change):
    cache = tmp_path / "cache"
    episode = load_episode(episode_dir)
    first = build_memory(episode, blip2, cache, SMALL, show_progress=False)
    model, settings, keep = blip2, SMALL, "all"
    if change == "face size":
        settings = ProjectionSettings(face_size=40)
    elif change == "adapter":
        from peft import get_peft_model
        from transformers import Blip2ForImageTextRetrieval

        from omnieqa.training.lora import lora_config

        adapter = tmp_path / "adapter"
        get_peft_model(Blip2ForImageTextRetrieval.from_pretrained(tiny_blip2), lora_config()).save_pretrained(adapter)
        model = load_model(f"blip2:local:{tiny_blip2}+local:{adapter}", device="cpu")
    elif change == "model":
        model = load_model(f"clip:local:{tiny_clip}", device="cpu")
    else:
        keep = "embeddings"
    counting = CountingModel(model)
    second = build_memory(episode, counting, cache, settings, keep=keep, show_progress=False)
    assert second.key != first.key and counting.encoded == 30


def test_killed_build_resumes_and_equals_uninterrupted(blip2, episode_dir, tmp_path):
    episode = load_episode(episode_dir)
    dying = CountingModel(blip2, fail_after=12)
    with pytest.raises(KeyboardInterrupt):
        build_memory(episode, dying, tmp_path / "cache", SMALL, batch_frames=1, show_progress=False)
    frames_dir = next((tmp_path / "cache").glob("*/frames"))
    assert len(list(frames_dir.glob("*.safetensors"))) == 2
    assert not list(frames_dir.glob(".*tmp")), "no partial files are left"
    assert sorted(p.name for p in frames_dir.parent.iterdir()) == ["frames"], "no settings or manifest yet"
    resumed_model = CountingModel(blip2)
    resumed = build_memory(episode, resumed_model, tmp_path / "cache", SMALL, show_progress=False)
    assert resumed_model.encoded == 18
    clean = build_memory(episode, blip2, tmp_path / "clean", SMALL, show_progress=False)
    for key in ("vision", "embedding"):
        torch.testing.assert_close(resumed.features()[key], clean.features()[key], rtol=0, atol=0)


# A child process that writes `path` with store.atomic_write and dies (or says so on its stdout and waits on its stdin)
# between writing its temporary file and renaming it into place, as a SIGKILL mid-write leaves it.
_WRITER = """import os, sys
from pathlib import Path
from omnieqa import store
os.replace = lambda a, b: os._exit(9) if sys.argv[2] == "die" else (print("renaming", flush=True), sys.stdin.read())
store.atomic_write(Path(sys.argv[1]), b"x" * 4096)
"""


def test_writers_killed_mid_write_leave_files_that_only_they_own(tmp_path):
    from omnieqa.store import remove_orphans

    folder = tmp_path / "frames"
    folder.mkdir()
    live = subprocess.Popen([sys.executable, "-c", _WRITER, str(folder / "a.safetensors"), "wait"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline() == "renaming\n", "the writer reached its rename"
        other_host = folder / ".b.safetensors.w1@00000000.x1y2.tmp"  # another host's writer: never ours to judge
        other_host.write_bytes(b"")
        unrelated = folder / ".notes.tmp"
        unrelated.write_bytes(b"")
        assert remove_orphans(folder) == [], "a live writer's file stays"
    finally:
        live.kill()
        live.wait()
    (orphan,) = [p for p in folder.glob(".a.safetensors.*.tmp")]
    assert remove_orphans(folder) == [orphan] and not orphan.exists()
    assert other_host.exists() and unrelated.exists()


def test_a_resumed_build_removes_what_a_killed_writer_left(blip2, episode_dir, tmp_path):
    episode = load_episode(episode_dir)
    memory = build_memory(episode, blip2, tmp_path / "cache", SMALL, show_progress=False)
    store = FrameStore(tmp_path / "cache" / memory.key)
    victim = store.path(memory.frame_hashes[2])
    victim.unlink()
    died = subprocess.run([sys.executable, "-c", _WRITER, str(victim), "die"])
    assert died.returncode == 9
    (orphan,) = victim.parent.glob(f".{victim.name}.*.tmp")
    counting = CountingModel(blip2)
    again = build_memory(episode, counting, tmp_path / "cache", SMALL, show_progress=False)
    assert counting.encoded == 6 and not orphan.exists() and not list(victim.parent.glob(".*.tmp"))
    torch.testing.assert_close(again.features()["vision"], memory.features()["vision"], rtol=0, atol=0)


def test_corrupt_manifest_and_tensor_files_are_rebuilt(blip2, episode_dir, tmp_path):
    cache = tmp_path / "cache"
    episode = load_episode(episode_dir)
    memory = build_memory(episode, blip2, cache, SMALL, show_progress=False)
    reference = memory.score(QUESTIONS).score
    manifest = next((cache / memory.key / "episodes").glob("*.json"))
    manifest.write_text("{ not json")
    store = FrameStore(cache / memory.key)
    flipped = store.path(memory.frame_hashes[1])
    data = bytearray(flipped.read_bytes())
    data[-100] ^= 0xFF  # a flipped bit in the tensor data: only the checksum can tell
    flipped.write_bytes(bytes(data))
    truncated = store.path(memory.frame_hashes[3])
    truncated.write_bytes(truncated.read_bytes()[:1000])
    counting = CountingModel(blip2)
    again = build_memory(episode, counting, cache, SMALL, show_progress=False)
    assert counting.encoded == 6, "the truncated file is caught at build time"
    np.testing.assert_allclose(again.score(QUESTIONS).score, reference, atol=1e-6)
    assert counting.encoded == 12, "the bit flip is caught by the checksum when read, and re-encoded"
    assert json.loads(manifest.read_text())["frames"][0]["hash"] == memory.frame_hashes[0]


def test_disk_budget_keeps_embeddings_and_recomputes_states(blip2, episode_dir, tmp_path):
    episode = load_episode(episode_dir)
    full = build_memory(episode, blip2, tmp_path / "cache", SMALL, show_progress=False)
    lean = build_memory(episode, blip2, tmp_path / "cache", SMALL, keep="embeddings", show_progress=False)
    assert set(lean.features()) == {"embedding", "itc"}
    # the vision states' bytes are what the disk budget saves (give or take the safetensors header's padding)
    assert full.disk_bytes() - lean.disk_bytes() >= full.features()["vision"].nbytes - 8 * len(episode.frames)
    np.testing.assert_allclose(lean.score(QUESTIONS).score, full.score(QUESTIONS).score, atol=1e-6)
    np.testing.assert_allclose(lean.embeddings(), full.embeddings(), atol=1e-7)


def test_perspective_frames_as_candidates(blip2, tmp_path):
    rng = np.random.default_rng(0)
    for i in range(3):
        write_image(tmp_path / "ep" / f"{i}.png", rng.integers(0, 256, (45, 80, 3), dtype=np.uint8))
    episode = load_episode(tmp_path / "ep")
    memory = build_memory(episode, blip2, tmp_path / "cache", ProjectionSettings("frames"), show_progress=False)
    assert memory.view_ids == ["000000", "000001", "000002"]
    views = materialize(episode, memory.views, 0)
    np.testing.assert_allclose(memory.score(QUESTIONS).score, blip2.score(blip2.encode(views), QUESTIONS).score,
                               atol=1e-6)
    from omnieqa.errors import EpisodeError

    with pytest.raises(EpisodeError, match="perspective"):
        build_memory(episode, blip2, tmp_path / "cache", ProjectionSettings("cube"), show_progress=False)


def _uncompressed_png_episode(folder, n=3, seed=0):
    """Frames as PNGs without compression: any pixels of the same shape give a file of the same size."""
    import cv2

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i}.png"), rng.integers(0, 256, (64, 128, 3), dtype=np.uint8),
                    [cv2.IMWRITE_PNG_COMPRESSION, 0])
    return folder


def _rewrite_keeping_size_and_mtime(path, seed):
    """Other pixels, the same byte count, and the old mtime put back (what `cp -p` or `rsync -a` leave)."""
    import cv2

    stat = path.stat()
    pixels = np.random.default_rng(seed).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    cv2.imwrite(str(path), pixels, [cv2.IMWRITE_PNG_COMPRESSION, 0])
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert (path.stat().st_size, path.stat().st_mtime_ns) == (stat.st_size, stat.st_mtime_ns)


@pytest.mark.parametrize("resolution_ns", [None, 0], ids=["default-rule", "records-trusted-at-once"])
def test_rewrite_restoring_size_and_mtime_is_re_encoded(blip2, tmp_path, monkeypatch, resolution_ns):
    # With resolution 0 every record is trusted as soon as it is written: only the inode and ctime can then tell.
    if resolution_ns is not None:
        from omnieqa.store import hashes

        monkeypatch.setattr(hashes, "RESOLUTION_NS", resolution_ns)
    folder = _uncompressed_png_episode(tmp_path / "ep")
    settings = ProjectionSettings(face_size=32)
    before = build_memory(load_episode(folder), blip2, tmp_path / "cache", settings, show_progress=False)
    old_vision = before.features()["vision"][6:12].clone()
    _rewrite_keeping_size_and_mtime(folder / "1.png", seed=99)
    counting = CountingModel(blip2)
    after = build_memory(load_episode(folder), counting, tmp_path / "cache", settings, show_progress=False)
    assert counting.encoded == 6, "the rewritten frame, and only it, is encoded again"
    assert after.frame_hashes[1] != before.frame_hashes[1] and after.frame_hashes[0] == before.frame_hashes[0]
    new_vision = after.features()["vision"][6:12]
    assert not torch.allclose(new_vision, old_vision)
    direct = blip2.encode(materialize(after.episode, after.views[6:12], 32))["vision"]
    torch.testing.assert_close(new_vision, direct)


def test_trusted_records_spare_rereading_unchanged_frames(blip2, tmp_path, monkeypatch):
    from omnieqa.store import hashes

    monkeypatch.setattr(hashes, "RESOLUTION_NS", 0)
    folder = _uncompressed_png_episode(tmp_path / "ep")
    build_memory(load_episode(folder), blip2, tmp_path / "cache", ProjectionSettings(face_size=32),
                 show_progress=False)
    reads = []
    original = hashes.file_hash
    monkeypatch.setattr(hashes, "file_hash", lambda path, *size: reads.append(path) or original(path, *size))
    build_memory(load_episode(folder), blip2, tmp_path / "cache", ProjectionSettings(face_size=32),
                 show_progress=False)
    assert reads == []
    (folder / "2.png").touch()  # a new ctime: that frame alone is read again
    build_memory(load_episode(folder), blip2, tmp_path / "cache", ProjectionSettings(face_size=32),
                 show_progress=False)
    assert [p.name for p in reads] == ["2.png"]


def test_a_build_that_fails_before_a_frame_is_done_leaves_no_memory_and_no_output_folder(blip2, episode_dir,
                                                                                        tmp_path):
    from omnieqa.ingest import ingest

    with pytest.raises(KeyboardInterrupt):
        ingest(load_episode(episode_dir), tmp_path / "out", 48, model=CountingModel(blip2, fail_after=0),
               cache_dir=tmp_path / "cache", show_progress=False)
    assert not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()


_SELECT = ["select", "Where is the bed?", "--face-size", "32", "--json", "--scores", "-q"]


def test_a_frame_file_with_a_corrupt_header_is_re_encoded(tiny_blip2, episode_dir, tmp_path):
    """Its first 16 bytes flipped (the header length and the start of the header): `select` re-encodes that
    frame alone and answers what a build that never saw the corruption answers."""
    from typer.testing import CliRunner

    from omnieqa.cli import app

    def select(cache):
        args = [_SELECT[0], str(episode_dir), *_SELECT[1:], "--model", f"blip2:local:{tiny_blip2}", "--cache", str(cache)]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        return {k: v for k, v in json.loads(result.stdout).items() if k != "seconds"}

    clean = select(tmp_path / "clean")
    select(tmp_path / "cache")
    files = sorted((tmp_path / "cache").glob("*/frames/*.safetensors"))
    victim = files[2]
    data = bytearray(victim.read_bytes())
    data[:16] = bytes(b ^ 0xFF for b in data[:16])
    victim.write_bytes(bytes(data))
    others = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in files if p != victim}
    assert select(tmp_path / "cache") == clean
    assert {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in others} == others, "the other frames are kept"
    store = FrameStore(victim.parent.parent)
    frame_hash = victim.stem
    assert store.looks_complete(frame_hash, victim.parent.parent.name), "the corrupt frame was written again"


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)], ids=["022", "077", "002"])
def test_written_files_get_the_mode_the_umask_gives_a_new_file(tmp_path, umask, mode):
    from omnieqa.store import atomic_write

    before = os.umask(umask)
    try:
        atomic_write(tmp_path / "sub" / "file.bin", b"data")
        (tmp_path / "plain").write_bytes(b"")  # what open() makes under the same umask
    finally:
        os.umask(before)
    assert (tmp_path / "sub" / "file.bin").stat().st_mode & 0o777 == mode == (tmp_path / "plain").stat().st_mode & 0o777


def test_a_write_syncs_the_file_then_its_folder_after_the_rename(tmp_path, monkeypatch):
    from omnieqa.store import atomic_write

    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append(("fsync", os.fstat(fd).st_ino)) or real_fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("replace",)) or real_replace(a, b))
    target = tmp_path / "folder" / "file.bin"
    atomic_write(target, b"data")
    folder = target.parent.stat().st_ino
    assert events == [("fsync", target.stat().st_ino), ("replace",), ("fsync", folder)]


def test_a_frame_file_written_before_the_store_package_is_read_as_it_was():
    """tests/data/old_store/frames holds a frame file the code before `omnieqa.store` wrote (its SOURCES.md): it
    is complete and read, bit for bit, so memories built then open without re-encoding."""
    store = FrameStore(Path(__file__).parent / "data" / "old_store")
    frame_hash, key = "0123456789abcdef0123456789abcdef", "c55da70f110ef0d2"
    assert store.looks_complete(frame_hash, key) and not store.looks_complete(frame_hash, "another key")
    got = store.read(frame_hash, key, ["embedding", "vision"])
    rng = np.random.default_rng(0)
    assert torch.equal(got["embedding"], torch.from_numpy(rng.standard_normal((6, 8)).astype(np.float16)))
    assert torch.equal(got["vision"], torch.from_numpy(rng.standard_normal((6, 3, 4)).astype(np.float32)))


def test_the_hash_ledger_keeps_the_records_of_a_process_that_wrote_while_it_hashed(tmp_path, monkeypatch):
    """Two processes sharing a cache: one records file `a` while the other is hashing `b` (after it read the
    ledger); the later write merges, under the ledger's lock, what is on disk by then, so both records stay."""
    from omnieqa.store import HashLedger, hashes

    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"a" * 100)
    b.write_bytes(b"b" * 100)
    original = hashes.hash_recorded

    def meanwhile(path, *args):
        if path == b:
            HashLedger(tmp_path / "cache").hashes([a])  # the other process, done before this one writes
        return original(path, *args)

    monkeypatch.setattr(hashes, "hash_recorded", meanwhile)
    HashLedger(tmp_path / "cache").hashes([b])
    records = json.loads((tmp_path / "cache" / "file-hashes.json").read_text())
    assert {Path(p).name: r["hash"] for p, r in records.items()} == {"a.bin": hashes.file_hash(a),
                                                                     "b.bin": hashes.file_hash(b)}
