"""The memory's store of refined views (SQLite): bit-exact round trips, what a killed or foreign writer leaves or a
damaged file never read as features, two processes writing at once, a second memory over the same cache encoding
nothing, and the older store of a memory migrated once."""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import CountingModel
from omnieqa.episode import load_episode
from omnieqa.layouts import ViewSpec
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.store import views as views_module
from omnieqa.store.views import ViewStore, name_digest
from omnieqa.views import CandidateView

DTYPES = [torch.float32, torch.float16, torch.bfloat16, torch.float64, torch.int64, torch.uint8]
OLD_STORE = Path(__file__).parent / "data" / "old_store"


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


# A writer that stores four views (acknowledged: "written"), then starts storing four more and stops after the
# second of them is handed to SQLite, inside the transaction ("mid-write"), waiting there to be killed.
_KILLED = textwrap.dedent("""
    import sys
    from pathlib import Path
    from omnieqa.store.views import ViewStore
    sys.path.insert(0, sys.argv[2])
    from test_store_views import _items

    class Stalling(list):
        def __iter__(self):
            for i, item in enumerate(list.__iter__(self)):
                if i == 2:
                    print("mid-write", flush=True)
                    sys.stdin.readline()
                yield item

    store = ViewStore(Path(sys.argv[1]), "key")
    store.write(_items("a", 4))
    print("written", flush=True)
    store.write(Stalling(_items("b", 4, seed=1)))
""")


def test_a_writer_killed_mid_write_loses_nothing_acknowledged_and_leaves_nothing_read(tmp_path):
    writer = subprocess.Popen([sys.executable, "-c", _KILLED, str(tmp_path), str(Path(__file__).parent)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline() == "written\n"
        assert writer.stdout.readline() == "mid-write\n"
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
    store = ViewStore(tmp_path, "key")
    got = store.read([f"{p}{i}" for p in "ab" for i in range(4)])
    assert set(got) == {"a0", "a1", "a2", "a3"} and all(_same(got[n], f) for n, f in _items("a", 4))
    later = _items("c", 2, seed=2)
    store.write(later)  # the killed writer's lock went with it
    got = ViewStore(tmp_path, "key").read(["a0", "c0", "c1", "b0"])
    assert set(got) == {"a0", "c0", "c1"} and all(_same(got[n], f) for n, f in later)


def test_damaged_rows_are_not_read(tmp_path):
    store = ViewStore(tmp_path, "key")
    items = _items("v", 5)
    store.write(items)
    con = sqlite3.connect(store.path)
    with con:  # one bit of v1's tensors flipped, v4 cut short, v2's bytes under v3's name: the checksums tell
        data = bytearray(con.execute("SELECT data FROM views WHERE digest = ?", [name_digest("v1")]).fetchone()[0])
        data[-3] ^= 0x01
        con.execute("UPDATE views SET data = ? WHERE digest = ?", [bytes(data), name_digest("v1")])
        con.execute("UPDATE views SET data = substr(data, 1, length(data) - 10) WHERE digest = ?",
                    [name_digest("v4")])
        con.execute("UPDATE views SET data = (SELECT data FROM views WHERE digest = ?) WHERE digest = ?",
                    [name_digest("v2"), name_digest("v3")])
    con.close()
    got = ViewStore(tmp_path, "key").read([n for n, _ in items])
    assert set(got) == {"v0", "v2"} and all(_same(got[n], f) for n, f in items if n in got)


@pytest.mark.parametrize("damage", ["overwritten", "truncated"])
def test_a_damaged_file_reads_as_empty_and_the_next_writer_replaces_it(tmp_path, damage):
    store = ViewStore(tmp_path, "key")
    items = _items("v", 40)
    store.write(items)
    reader = ViewStore(tmp_path, "key")
    assert len(reader.read(["v0"])) == 1  # a reader that holds the file open
    del store
    raw = bytearray(reader.path.read_bytes())
    if damage == "overwritten":
        raw[:100] = os.urandom(100)
    else:
        del raw[len(raw) // 3:]
    reader.path.write_bytes(bytes(raw))
    fresh = ViewStore(tmp_path, "key")
    got = fresh.read([n for n, _ in items])
    assert all(_same(got[n], f) for n, f in items if n in got)  # what is read at all is intact
    fresh.write(items[:1])
    for store in (ViewStore(tmp_path, "key"), reader, fresh):
        got = store.read([n for n, _ in items])
        assert set(got) <= {n for n, _ in items} and "v0" in got and _same(got["v0"], items[0][1])


def test_another_keys_store_is_never_read_and_a_writer_empties_it(tmp_path):
    ViewStore(tmp_path, "key").write(_items("v", 3))
    other = ViewStore(tmp_path, "other key")  # e.g. a memory folder copied under another key's name
    assert other.read(["v0", "v1"]) == {}
    other.write(_items("w", 1))
    assert ViewStore(tmp_path, "key").read(["v0"]) == {} and set(other.read(["v0", "w0"])) == {"w0"}


_WRITER = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np, torch
    from omnieqa.store.views import ViewStore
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
    assert sqlite3.connect(ViewStore(tmp_path, "key").path).execute("SELECT count(*) FROM views").fetchone() == (150,)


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
    first = CountingModel(blip2)
    memory = build_memory(episode, first, tmp_path, small, show_progress=False)
    built = first.encoded
    reference = memory.view_features(views)
    assert first.encoded - built == 13 and set(reference) == set(blip2.feature_keys)
    second = CountingModel(blip2)
    memory = build_memory(episode, second, tmp_path, small, show_progress=False)
    assert _same(memory.view_features(views), reference) and second.encoded == 0
    # the last row written cut short: that view only is encoded again, and its features are the view's
    with sqlite3.connect(memory.view_store.path) as con:
        con.execute("UPDATE views SET data = substr(data, 1, length(data) - 10) WHERE rowid = "
                    "(SELECT max(rowid) FROM views)")
    third = CountingModel(blip2)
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
    counting = CountingModel(blip2)
    lean = build_memory(episode, counting, tmp_path, small, keep="embeddings", show_progress=False)
    features = lean.view_features(views)
    assert counting.encoded == 13 and lean.view_store.size() == size
    torch.testing.assert_close(features["embedding"], reference["embedding"], rtol=0, atol=1e-5)


def _old_fixture_tensors(seed: int, n: int) -> dict[str, torch.Tensor]:
    """The tensors tests/data/old_store was written with (its SOURCES.md)."""
    rng = np.random.default_rng(seed)
    return {"embedding": torch.from_numpy(rng.standard_normal((n, 8)).astype(np.float16)),
            "vision": torch.from_numpy(rng.standard_normal((n, 3, 4)).astype(np.float32))}


OLD_KEY = "c55da70f110ef0d2"
OLD_NAMES = {f"0123456789abcdef0123456789abcdef-y{10 * i}p0f90": (100 + i if i < 2 else 200 + i) for i in range(5)}


def test_a_store_of_the_older_format_is_migrated_once_and_reads_the_same_tensors(tmp_path, monkeypatch):
    folder = shutil.copytree(OLD_STORE / "views", tmp_path / "views")
    migrations = []
    read_old = views_module.read_old_views
    monkeypatch.setattr(views_module, "read_old_views", lambda *a: migrations.append(a) or read_old(*a))
    got = ViewStore(folder, OLD_KEY).read(list(OLD_NAMES))
    assert set(got) == set(OLD_NAMES) and len(migrations) == 1
    for name, seed in OLD_NAMES.items():  # y20 was written twice: the later write wins, as it did
        assert _same(got[name], _old_fixture_tensors(seed, 1))
    assert not (folder / "store.index").exists() and not (folder / "store.data").exists()
    again = ViewStore(folder, OLD_KEY)
    assert set(again.read(list(OLD_NAMES))) == set(OLD_NAMES) and len(migrations) == 1, "migrated once"
    again.write([("new", _old_fixture_tensors(7, 1))])
    assert set(ViewStore(folder, OLD_KEY).read([*OLD_NAMES, "new"])) == {*OLD_NAMES, "new"}


def test_an_older_store_of_another_key_is_not_migrated(tmp_path):
    folder = shutil.copytree(OLD_STORE / "views", tmp_path / "views")
    assert ViewStore(folder, "another key").read(list(OLD_NAMES)) == {}
    assert not (folder / "store.index").exists()
    assert ViewStore(folder, OLD_KEY).read(list(OLD_NAMES)) == {}
