"""The memory's store of refined views: bit-exact round trips, what a killed or foreign writer leaves never read as
features, two processes appending at once, and a second memory over the same cache encoding nothing."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.episode import load_episode
from omnieqa.layouts import ViewSpec
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.view_store import ViewStore, encode_record
from omnieqa.views import CandidateView

DTYPES = [torch.float32, torch.float16, torch.bfloat16, torch.float64, torch.int64, torch.uint8]


def _random_tensor(rng: np.random.Generator, dtype: torch.dtype, shape: tuple[int, ...]) -> torch.Tensor:
    """Any bit pattern of the dtype (NaNs, infinities and subnormals included)."""
    n = int(np.prod(shape)) * dtype.itemsize
    return torch.frombuffer(bytearray(rng.bytes(n)), dtype=dtype).reshape(shape)


def _same(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and
                                    torch.equal(a[k].view(torch.uint8), b[k].view(torch.uint8)) for k in a)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.integers(1, 6), min_size=1, max_size=6))
def test_views_round_trip_bit_exactly(tmp_path_factory, seed, batches):
    rng = np.random.default_rng(seed)
    folder = tmp_path_factory.mktemp("views")
    keys = [(k, DTYPES[rng.integers(len(DTYPES))], (1, *map(int, rng.integers(1, 40, rng.integers(1, 3)))))
            for k in "abc"]
    written, store = {}, ViewStore(folder, "key")
    for size in batches:
        names = [f"{rng.integers(8)}-y{rng.integers(-180, 180)}p0f90" for _ in range(size)]  # repeats: latest wins
        items = [(n, {k: _random_tensor(rng, dtype, tuple(shape)) for k, dtype, shape in keys}) for n in names]
        store.write(items)
        written.update(items)
    for reader in (store, ViewStore(folder, "key")):  # the writer itself, and a reader in a new process's place
        got = reader.read([*written, "never-written"])
        assert set(got) == set(written) and all(_same(got[n], written[n]) for n in written)
    assert ViewStore(folder, "another key").read(list(written)) == {}  # another memory's store reads nothing


def _items(prefix: str, n: int, seed: int = 0) -> list[tuple[str, dict]]:
    rng = np.random.default_rng(seed)
    return [(f"{prefix}{i}", {"probs": _random_tensor(rng, torch.float32, (1, 50)),
                              "embedding": _random_tensor(rng, torch.float16, (1, 20))}) for i in range(n)]


def test_what_a_killed_writer_left_is_never_read_and_is_cut_off(tmp_path):
    store = ViewStore(tmp_path, "key")
    first = _items("a", 4)
    store.write(first)
    good_data, good_index = store.data_path.stat().st_size, store.index_path.stat().st_size
    # a writer killed mid-append: its records but the end of the last, and part of an entry
    with open(store.data_path, "ab") as f:
        f.write(b"".join(encode_record(features) for _, features in _items("b", 3))[:-5])
    with open(store.index_path, "ab") as f:
        f.write(b"\x07" * 23)
    assert set(ViewStore(tmp_path, "key").read(["a0", "a3", "b0"])) == {"a0", "a3"}
    later = _items("c", 2, seed=1)
    ViewStore(tmp_path, "key").write(later)
    record = len(encode_record(later[0][1]))
    assert store.data_path.stat().st_size == good_data + 2 * record, "the torn record was cut off, not kept"
    entry = (good_index - 64) // len(first)  # after the 64-byte header
    assert store.index_path.stat().st_size == good_index + 2 * entry, "so was the torn entry"
    got = ViewStore(tmp_path, "key").read(["a0", "a1", "a2", "a3", "c0", "c1"])
    assert all(_same(got[n], f) for n, f in first + later)


def test_cut_or_damaged_records_are_not_read(tmp_path):
    store = ViewStore(tmp_path, "key")
    items = _items("v", 5)
    store.write(items)
    size = store.data_path.stat().st_size
    record = size // 5
    data = bytearray(store.data_path.read_bytes())
    data[record + 100] ^= 0x01  # one bit of v1's tensors
    store.data_path.write_bytes(bytes(data[:size - record // 2]))  # and v4 cut in half
    reader = ViewStore(tmp_path, "key")
    got = reader.read([n for n, _ in items])
    assert set(got) == {"v0", "v2", "v3"} and all(_same(got[n], f) for n, f in items if n in got)
    # a writer finds entries pointing past the data (records lost with the machine): the store starts again,
    # and a reader that knew the old entries reads the new ones
    ViewStore(tmp_path, "key").write(items[1:2])
    for store in (ViewStore(tmp_path, "key"), reader):
        got = store.read([n for n, _ in items])
        assert set(got) == {"v1"} and _same(got["v1"], items[1][1])


_WRITER = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np, torch
    from omnieqa.view_store import ViewStore
    folder, who = Path(sys.argv[1]), sys.argv[2]
    rng = np.random.default_rng(ord(who))
    print("ready", flush=True)
    sys.stdin.readline()  # both start writing at once: when the test, having heard both are ready, says go
    for batch in range(25):
        store = ViewStore(folder, "key")  # a new handle now and then, as separate memories would be
        store.write([(f"{who}{batch}-{i}", {"x": torch.from_numpy(rng.standard_normal((1, 300), np.float32))})
                     for i in range(3)])
""")


def test_two_processes_appending_at_once_lose_nothing(tmp_path):
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path), who], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True) for who in "pq"]
    assert [p.stdout.readline() for p in procs] == ["ready\n"] * 2
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.close()
    assert [p.wait() for p in procs] == [0, 0]
    got = ViewStore(tmp_path, "key").read([f"{who}{b}-{i}" for who in "pq" for b in range(25) for i in range(3)])
    assert len(got) == 150
    for who in "pq":  # each writer's values, regenerated here
        rng = np.random.default_rng(ord(who))
        for b in range(25):
            for i in range(3):
                assert np.array_equal(got[f"{who}{b}-{i}"]["x"].numpy(), rng.standard_normal((1, 300), np.float32))
    assert ViewStore(tmp_path, "key").data_path.stat().st_size == 150 * len(encode_record(got["p0-0"]))


class _Counting:
    """A relevance model that counts the views it encodes."""

    def __init__(self, model):
        self.inner, self.encoded = model, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def encode(self, views):
        self.encoded += len(views)
        return self.inner.encode(views)


@pytest.fixture(scope="module")
def blip2(tiny_blip2):
    return load_model(f"blip2:local:{tiny_blip2}", device="cpu")


def test_a_second_memory_reads_the_probed_views_and_encodes_nothing(blip2, sample_episode_dir, tmp_path):
    episode = load_episode(sample_episode_dir)
    small = ProjectionSettings(face_size=48)
    rng = np.random.default_rng(0)
    views = [CandidateView.looking(int(rng.integers(len(episode))),
                                   ViewSpec(*rng.uniform([-180, -90, 60], [180, 90, 120])))
             for _ in range(12)]
    views += [views[3], CandidateView(0, "front")]  # a repeat, and a layout view asked for as a refined one
    first = _Counting(blip2)
    memory = build_memory(episode, first, tmp_path, small, show_progress=False)
    built = first.encoded
    reference = memory.view_features(views)
    assert first.encoded - built == 13 and set(reference) == set(blip2.feature_keys)
    second = _Counting(blip2)
    memory = build_memory(episode, second, tmp_path, small, show_progress=False)
    assert _same(memory.view_features(views), reference) and second.encoded == 0
    # the last record cut short: that view only is encoded again, and its features are the view's
    store = memory.view_store
    with open(store.data_path, "r+b") as f:
        f.truncate(store.data_path.stat().st_size - 10)
    third = _Counting(blip2)
    memory = build_memory(episode, third, tmp_path, small, show_progress=False)
    assert third.encoded == 0
    again = memory.view_features(views)
    assert third.encoded == 1
    for key in reference:
        torch.testing.assert_close(again[key], reference[key], rtol=0, atol=1e-5)
    # the disk budget stores no vision states: they are encoded again when asked for, and not stored again
    lean = build_memory(episode, blip2, tmp_path, small, keep="embeddings", show_progress=False)
    lean.view_features(views)
    size = lean.view_store.size()
    counting = _Counting(blip2)
    lean = build_memory(episode, counting, tmp_path, small, keep="embeddings", show_progress=False)
    features = lean.view_features(views)
    assert counting.encoded == 13 and lean.view_store.size() == size
    torch.testing.assert_close(features["embedding"], reference["embedding"], rtol=0, atol=1e-5)
