"""Where a memory's state features live (`omnieqa.residency`): in RAM, or memory-mapped from its frame files when
they do not fit the RAM budget, and scored the same either way, bit for bit; an append past the budget maps them."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from omnieqa.episode import load_episode
from omnieqa.errors import ParameterError
from omnieqa.growth import PartedRows
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.residency import MemoryBudget, parse_size

SMALL = ProjectionSettings(face_size=32)
QUESTIONS = ["where is the bed", "is there a tv", "what is on the wall"]
TINY = MemoryBudget(ram=1)  # no state fits: every one is mapped


@st.composite
def parted(draw):
    sizes = draw(st.lists(st.integers(1, 5), min_size=1, max_size=6))
    parts = [torch.randn(n, 3) for n in sizes]
    return parts, torch.cat(parts)


@settings(max_examples=60, deadline=None)
@given(parted(), st.data())
def test_parted_rows_read_as_the_concatenation(data_parts, data):
    parts, whole = data_parts
    rows = PartedRows(parts)
    n = whole.shape[0]
    assert rows.shape == whole.shape and rows.nbytes == whole.nbytes
    a, b = sorted(data.draw(st.tuples(st.integers(0, n), st.integers(0, n))))
    assert torch.equal(rows[a:b], whole[a:b])
    index = data.draw(st.lists(st.integers(-n, n - 1), max_size=12))
    assert torch.equal(rows[torch.tensor(index, dtype=torch.long)], whole[torch.tensor(index, dtype=torch.long)])
    with pytest.raises(IndexError):
        rows[[n]]


@settings(max_examples=40, deadline=None)
@given(parted(), st.data())
def test_a_first_n_view_never_sees_later_rows_and_appending_to_it_leaves_the_owner(data_parts, data):
    parts, whole = data_parts
    owner = PartedRows(parts)
    n = data.draw(st.integers(1, whole.shape[0]))
    view = owner.first(n)
    owner.append([torch.randn(2, 3)])
    assert torch.equal(view[0:n], whole[:n]) and view.shape[0] == n
    grown = torch.cat([owner[0:owner.shape[0]]])
    extra = torch.randn(3, 3)
    view.append([extra])
    assert torch.equal(view[0:n + 3], torch.cat([whole[:n], extra])), "a view appends after its own rows"
    assert torch.equal(owner[0:owner.shape[0]], grown), "and never writes through to the owner"


def test_sizes_parse_in_binary_units_and_bad_ones_name_the_option():
    assert parse_size("512M", "--ram-budget") == 512 << 20
    assert parse_size("1.5G", "--ram-budget") == 3 << 29
    assert parse_size("8GiB", "--ram-budget") == 8 << 30
    assert parse_size("1000", "--ram-budget") == 1000
    assert parse_size("auto", "--ram-budget") is None and parse_size(None, "x") is None
    with pytest.raises(ParameterError, match=r"--device-budget '12 apples': a size such as 512M"):
        MemoryBudget.parse("auto", "12 apples")


def test_levels_follow_the_budgets():
    budget = MemoryBudget(ram=100, device=1000)
    assert budget.level(100, "cpu") == "ram" and budget.level(101, "cpu") == "mapped"
    assert MemoryBudget().level(1, "cpu") == "ram", "auto: half the available RAM"


@pytest.fixture(scope="module")
def blip2(tiny_blip2):
    return load_model(f"blip2:local:{tiny_blip2}", device="cpu")


@pytest.fixture(scope="module")
def episode(sample_episode_dir, tmp_path_factory):
    return load_episode(shutil.copytree(sample_episode_dir, tmp_path_factory.mktemp("ep") / "episode"))


def _mapped_from(tensor: torch.Tensor, folder) -> bool:
    """Whether the tensor's bytes lie in a memory map of a file under `folder` (this process's /proc maps)."""
    pointer = tensor.data_ptr()
    with open("/proc/self/maps") as maps:
        for line in maps:
            fields = line.split()
            begin, end = (int(x, 16) for x in fields[0].split("-"))
            if begin <= pointer < end:
                return len(fields) > 5 and fields[5].startswith(str(folder))
    return False


def _assert_scores_equal(a, b):
    for shortlist in (None, 5):
        x, y = a.score(QUESTIONS, shortlist=shortlist), b.score(QUESTIONS, shortlist=shortlist)
        assert np.array_equal(x.score, y.score) and np.array_equal(x.probability, y.probability)


def test_states_over_the_ram_budget_stay_mapped_and_score_bit_for_bit_the_same(blip2, episode, tmp_path):
    cache = tmp_path / "cache"
    resident = build_memory(episode, blip2, cache, SMALL, show_progress=False)
    mapped = build_memory(episode, blip2, cache, SMALL, show_progress=False, budget=TINY)
    vision = mapped.features()["vision"]
    assert isinstance(vision, PartedRows) and isinstance(resident.features()["vision"], torch.Tensor)
    assert all(_mapped_from(part, mapped.root / "frames") for part in vision.parts)
    assert not _mapped_from(mapped.features()["embedding"], cache), "the light features are read into RAM"
    assert torch.equal(vision[0:len(vision)], resident.features()["vision"])
    _assert_scores_equal(mapped, resident)
    assert np.array_equal(mapped.embeddings(), resident.embeddings())


class _CPUAsDevice(MemoryBudget):
    """A budget that treats the CPU as a device, so the device level and leaving it run here."""

    def level(self, state_bytes, device):
        if state_bytes <= self.device:
            return "device"
        return "ram" if state_bytes <= self.ram_bytes() else "mapped"


def _fitting(blip2, episode, cache, frames):
    """Bytes of the vision states of `frames` frames' faces."""
    first = replace(episode, frames=episode.frames[:1])
    return build_memory(first, blip2, cache, SMALL, show_progress=False).features()["vision"][0].nbytes * 6 * frames


@pytest.mark.parametrize("where,then", [("ram", "mapped"), ("mapped", "mapped"), ("device", "ram"),
                                        ("device", "mapped")])
def test_an_append_past_the_budget_lowers_the_states_and_each_memory_keeps_its_own(blip2, episode, tmp_path, where,
                                                                                   then):
    cache = tmp_path / "cache"
    two = _fitting(blip2, episode, cache, 2)  # the first two frames' states; the episode has more
    budget = {("ram", "mapped"): MemoryBudget(ram=two), ("mapped", "mapped"): TINY,
              ("device", "ram"): _CPUAsDevice(ram=100 * two, device=two),
              ("device", "mapped"): _CPUAsDevice(ram=two, device=two)}[where, then]
    small = build_memory(replace(episode, frames=episode.frames[:2]), blip2, cache, SMALL, show_progress=False,
                         budget=budget)
    before = small.score(QUESTIONS)
    held = small.features()["vision"]
    assert small._lineage.level == where
    grown = small.extended(episode)
    assert grown._lineage.level == then
    assert isinstance(grown.features()["vision"], PartedRows if then == "mapped" else torch.Tensor)
    assert small.features()["vision"] is held and len(held) == len(small.views), "the smaller one keeps its rows"
    assert np.array_equal(before.score, small.score(QUESTIONS).score)
    _assert_scores_equal(grown, build_memory(episode, blip2, tmp_path / "clean", SMALL, show_progress=False))


def test_a_disk_budget_memory_whose_states_do_not_fit_the_ram_budget_is_refused(blip2, episode, tmp_path):
    lean = build_memory(episode, blip2, tmp_path / "cache", SMALL, keep="embeddings", show_progress=False,
                        budget=TINY)
    with pytest.raises(ParameterError, match=r"keeps no vision on disk \(--keep embeddings\).*--ram-budget"):
        lean.score(QUESTIONS)


def test_the_cli_selects_the_same_under_any_budget_and_refuses_a_bad_one_in_one_line(tiny_blip2, episode, tmp_path):
    from typer.testing import CliRunner

    from omnieqa.cli import app

    runner = CliRunner()
    base = ["select", str(episode.root), "where is the bed", "--model", f"blip2:local:{tiny_blip2}", "--face-size",
            "32", "--cache", str(tmp_path / "c"), "--device", "cpu", "-q", "--json", "--scores"]
    default = runner.invoke(app, base)
    mapped = runner.invoke(app, [*base, "--ram-budget", "1", "--device-budget", "1K"])
    assert default.exit_code == 0 and mapped.exit_code == 0, default.output + mapped.output
    a, b = json.loads(default.stdout), json.loads(mapped.stdout)
    a.pop("seconds", None), b.pop("seconds", None)
    assert a == b
    bad = runner.invoke(app, [*base, "--ram-budget", "lots"])
    assert bad.exit_code == 2 and bad.stderr.strip().splitlines() == [
        "error: --ram-budget 'lots': a size such as 512M, 8G or 1.5G (bytes, binary units), or auto"], bad.output


def test_each_mapped_frame_file_takes_one_of_the_kernels_map_slots(tmp_path):
    from omnieqa.residency import free_map_slots

    if free_map_slots() is None:
        pytest.skip("the kernel does not say how many maps a process may make (not Linux)")
    files = []
    for i in range(12):
        (tmp_path / f"{i}.bin").write_bytes(bytes(4096))
    before = free_map_slots()
    files = [np.memmap(tmp_path / f"{i}.bin", dtype=np.uint8, mode="c") for i in range(12)]
    assert before - free_map_slots() == len(files)


@pytest.mark.parametrize("when", ["open", "append"])
def test_more_frames_to_map_than_the_kernel_allows_is_refused_before_any_is_mapped(blip2, episode, tmp_path,
                                                                                   monkeypatch, when):
    """A memory whose states must be mapped from more frame files than the kernel's vm.max_map_count leaves is a
    one-line ParameterError naming the limit and the --ram-budget that would avoid it, before any is mapped (mmap
    itself fails with ENOMEM, which used to read as an unreadable frame and re-encoded it)."""
    import omnieqa.residency as residency
    from omnieqa.store import FrameStore

    cache = tmp_path / "cache"
    frames = len(episode.frames)
    build_memory(episode, blip2, cache, SMALL, show_progress=False)  # every frame stored
    small = build_memory(replace(episode, frames=episode.frames[:2]), blip2, cache, SMALL, show_progress=False,
                         budget=MemoryBudget(ram=_fitting(blip2, episode, cache, 2)))
    held = small.features()["vision"]  # in RAM; an append past the budget maps every frame's states
    mapped = []
    real_map = FrameStore.map
    monkeypatch.setattr(FrameStore, "map", lambda self, *a: mapped.append(a) or real_map(self, *a))
    monkeypatch.setattr(residency, "free_map_slots", lambda: residency.MAP_MARGIN + 1)  # room for one file
    with pytest.raises(ParameterError, match=rf"from {frames - 1 if when == 'open' else frames} frame files.*"
                                             r"vm\.max_map_count.*--ram-budget of at least \d+M"):
        if when == "open":
            build_memory(episode, blip2, cache, SMALL, show_progress=False, budget=TINY).features()
        else:
            small.extended(episode)
    assert len(mapped) == (1 if when == "open" else 0), "the first frame (which sizes the states) only"
    if when == "append":
        assert small._lineage.level == "ram" and small.features()["vision"] is held, \
            "a refused append leaves the memory as it was"
        monkeypatch.setattr(residency, "free_map_slots", lambda: None)
        _assert_scores_equal(small.extended(episode), build_memory(episode, blip2, cache, SMALL, show_progress=False))


def test_a_map_the_kernel_refuses_is_an_error_not_a_frame_to_encode_again(blip2, episode, tmp_path, monkeypatch):
    import errno

    from omnieqa.store import FrameStore

    memory = build_memory(episode, blip2, tmp_path / "cache", SMALL, show_progress=False)
    store = FrameStore(memory.root)

    def refused(*args, **kwargs):
        raise OSError(errno.ENOMEM, "Cannot allocate memory")

    monkeypatch.setattr(np, "memmap", refused)
    with pytest.raises(OSError, match="Cannot allocate memory"):
        store.map(memory.frame_hashes[0], memory.key, memory.stored_keys)
