"""A memory that grows: an append encodes only the new frames, and equals a build over all of them tensor for
tensor; a memory keeps its own views after later appends; a kill -9 inside an append loses nothing written."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from omnieqa.episode import load_episode
from omnieqa.errors import EpisodeError
from conftest import CountingModel
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model

SMALL = ProjectionSettings(face_size=32)
QUESTIONS = ["where is the bed", "is there a tv"]


@pytest.fixture(scope="module")
def models(tiny_blip2):
    return {"lite": load_model("lite", device="cpu"), "blip2": load_model(f"blip2:local:{tiny_blip2}", device="cpu")}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The cache of the from-scratch builds the appends are compared with (each frame encoded there once)."""
    return tmp_path_factory.mktemp("clean")


@pytest.fixture(scope="module")
def episode(sample_episode_dir, tmp_path_factory):
    return load_episode(shutil.copytree(sample_episode_dir, tmp_path_factory.mktemp("ep") / "episode"))


def _prefix(episode, n):
    return replace(episode, frames=episode.frames[:n])


def _assert_same(grown, built):
    assert grown.view_ids == built.view_ids and grown.frame_hashes == built.frame_hashes
    assert grown.content_key == built.content_key and grown.disk_bytes() == built.disk_bytes()
    for mine, theirs in ((grown.features(), built.features()), (grown.scoring_features(), built.scoring_features())):
        assert set(mine) == set(theirs)
        for key in mine:
            torch.testing.assert_close(mine[key], theirs[key], rtol=0, atol=0)
    a, b = grown.score(QUESTIONS), built.score(QUESTIONS)
    torch.testing.assert_close(torch.as_tensor(a.score), torch.as_tensor(b.score), rtol=0, atol=0)


@pytest.mark.parametrize("name", ["lite", "blip2"])
@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(splits=st.lists(st.integers(1, 4), min_size=1, max_size=2, unique=True).map(sorted),
       load_first=st.booleans())
def test_appends_equal_a_build_over_all_frames(models, episode, clean, tmp_path_factory, name, splits, load_first):
    model = models[name]
    cache = tmp_path_factory.mktemp("cache")  # a fresh one: the appends encode their frames
    sizes = [*splits, len(episode)]
    memory = build_memory(_prefix(episode, sizes[0]), model, cache, SMALL, show_progress=False)
    if load_first:  # buffers loaded before the appends grow them; else the grown memory loads its own once
        memory.scoring_features()
    memories = [memory]
    for n in sizes[1:]:
        memories.append(memories[-1].extended(_prefix(episode, n)))
    for n, grown in zip(sizes, memories):  # every memory still holds exactly its own first frames' views
        _assert_same(grown, build_memory(_prefix(episode, n), model, clean, SMALL, show_progress=False))


def test_an_append_encodes_reads_and_records_only_the_new_frames(models, episode, tmp_path, monkeypatch):
    from omnieqa.store.frames import FrameStore

    counting = CountingModel(models["blip2"])
    first = build_memory(_prefix(episode, 2), counting, tmp_path, SMALL, show_progress=False)
    first.scoring_features()
    reads = []
    monkeypatch.setattr(FrameStore, "read", lambda self, *a: reads.append(a) or None)
    grown = build_memory(episode, counting, tmp_path, SMALL, show_progress=False, base=first)
    grown.scoring_features()
    assert counting.encoded == 6 * len(episode) and reads == [], "old frames are neither encoded nor read again"
    journal = next(tmp_path.glob("*/episodes/*.jsonl")).read_text().splitlines()
    assert len(journal) == len(episode) - 2
    monkeypatch.undo()
    again = CountingModel(models["blip2"])
    reopened = build_memory(episode, again, tmp_path, SMALL, show_progress=False)
    assert again.encoded == 0 and reopened.frame_hashes == grown.frame_hashes
    assert not list(tmp_path.glob("*/episodes/*.jsonl")), "a build writes the whole manifest and drops the journal"


def test_a_second_branch_from_an_old_memory_leaves_the_first_intact(models, episode, tmp_path):
    model = models["lite"]
    base = build_memory(_prefix(episode, 1), model, tmp_path, SMALL, show_progress=False)
    base.scoring_features()
    long = base.extended(_prefix(episode, 3))
    other = replace(episode, frames=(episode.frames[0], episode.frames[2]))
    branch = base.extended(other)
    clean = tmp_path / "clean"
    _assert_same(long, build_memory(_prefix(episode, 3), model, clean, SMALL, show_progress=False))
    _assert_same(branch, build_memory(other, model, clean, SMALL, show_progress=False))


def test_an_append_under_the_disk_budget_equals_a_lean_build(models, episode, tmp_path):
    """--keep embeddings: the appended frames' vision states are recomputed, and the prepared rows grow with them."""
    model = models["blip2"]
    lean = build_memory(_prefix(episode, 2), model, tmp_path / "cache", SMALL, keep="embeddings", show_progress=False)
    lean.scoring_features()
    grown = lean.extended(episode)
    assert set(grown.features()) == {"embedding", "itc"}
    _assert_same(grown, build_memory(episode, model, tmp_path / "clean", SMALL, keep="embeddings",
                                     show_progress=False))


def test_an_episode_that_does_not_begin_with_the_memory_is_refused(models, episode, tmp_path):
    base = build_memory(_prefix(episode, 2), models["lite"], tmp_path, SMALL, show_progress=False)
    with pytest.raises(EpisodeError, match=r"does not extend the memory of .* \(2 frames\): its first frames"):
        base.extended(replace(episode, frames=episode.frames[1:]))


# A child that builds the memory of the first 2 frames, then appends the rest with batches of one frame, saying
# "encoding N" before each batch; the test kills it (SIGKILL) when it reports the 2nd appended batch.
_APPENDER = """import sys
from dataclasses import replace
from omnieqa.episode import load_episode
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
episode = load_episode(sys.argv[1])
model = load_model(f"blip2:local:{sys.argv[3]}", device="cpu")
encode = model.encode
def announcing(views):
    print("encoding", len(views), flush=True)
    sys.stdin.readline()
    return encode(views)
first = build_memory(replace(episode, frames=episode.frames[:2]), model, sys.argv[2],
                     ProjectionSettings(face_size=32), show_progress=False)
model.encode = announcing
first.extended(episode, batch_frames=1)
"""


def test_a_kill_inside_an_append_then_a_reopen_equals_an_uninterrupted_build(models, episode, tmp_path,
                                                                             tiny_blip2):
    child = subprocess.Popen([sys.executable, "-c", _APPENDER, str(episode.root), str(tmp_path / "cache"),
                              str(tiny_blip2)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")})
    try:
        assert child.stdout.readline() == "encoding 6\n"
        child.stdin.write("\n")
        child.stdin.flush()  # the first appended frame is written; killed while the second is being encoded
        assert child.stdout.readline() == "encoding 6\n"
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
    frames = list((tmp_path / "cache").glob("*/frames/*.safetensors"))
    assert len(frames) == 3, "the two frames built and the one appended before the kill are on disk"
    counting = CountingModel(models["blip2"])
    reopened = build_memory(episode, counting, tmp_path / "cache", SMALL, show_progress=False)
    assert counting.encoded == 6 * (len(episode) - 3)
    _assert_same(reopened, build_memory(episode, models["blip2"], tmp_path / "clean", SMALL, show_progress=False))


def test_embeddings_are_each_memorys_own_rows(models, episode, tmp_path):
    """`embeddings()` is kept per memory object: one computed before an append stays the short memory's, and the
    grown memory and a second branch from the short one get rows for all of their own views."""
    import numpy as np

    model = models["lite"]
    base = build_memory(_prefix(episode, 2), model, tmp_path, SMALL, show_progress=False)
    short = base.embeddings()
    assert short.shape[0] == len(base.views) and base.embeddings() is short and not short.flags.writeable
    grown = base.extended(episode)
    branch = base.extended(replace(episode, frames=(*episode.frames[:2], episode.frames[3])))
    for memory in (grown, branch):
        got = memory.embeddings()
        assert got.shape[0] == len(memory.views) > len(base.views)
        np.testing.assert_array_equal(got, model.embed(memory.features()))
        np.testing.assert_array_equal(got[:len(base.views)], short)
    assert base.embeddings().shape == short.shape
