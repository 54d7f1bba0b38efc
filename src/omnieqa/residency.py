"""Where a memory keeps the heavy features it scores with (a model's `state_keys`: BLIP-2's vision states, 1.9 MB a
view in fp16): on the model's device, in RAM, or memory-mapped from the memory's frame files and read chunk by
chunk as questions are scored. A `MemoryBudget` decides, from the states' total size, as `keep` decides what the
disk holds. Scores do not depend on where the states are: every level scores the same chunks in the same order.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

import torch

from .errors import ParameterError
from .growth import PartedRows

Level = Literal["device", "ram", "mapped"]
LEVELS: tuple[str, ...] = ("device", "ram", "mapped")  # from the fastest to the leanest
AUTO = "auto"
_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgt]?)i?b?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}

Features = dict[str, torch.Tensor]


def parse_size(text: str | int | None, what: str) -> int | None:
    """Bytes of a size such as 512M, 8G, 1.5GiB or 1000000 (binary units), or None for "auto"/None;
    ParameterError naming `what` for anything else."""
    if text is None or (isinstance(text, str) and text.strip().lower() == AUTO):
        return None
    match = _SIZE.match(str(text))
    if match is None:
        raise ParameterError(f"{what} {text!r}: a size such as 512M, 8G or 1.5G (bytes, binary units), or auto")
    return int(float(match.group(1)) * _UNITS[match.group(2).lower()])


def available_ram() -> int:
    """Bytes of RAM available now (Linux's MemAvailable: free plus reclaimable page cache), else free RAM."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) << 10
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


@dataclass(frozen=True)
class MemoryBudget:
    """How many bytes of a memory's state features may stay on a GPU (`device`) and in RAM (`ram`); None: half
    of what is free when the memory is first prepared. States within the device budget are kept on the GPU (a
    CPU model's device budget is its RAM budget); else within the RAM budget in RAM, moved to the GPU chunk by
    chunk; else memory-mapped from the frame files. Not part of any key: it changes where, never what."""

    ram: int | None = None
    device: int | None = None

    @classmethod
    def parse(cls, ram: str | int | None = AUTO, device: str | int | None = AUTO) -> "MemoryBudget":
        return cls(parse_size(ram, "--ram-budget"), parse_size(device, "--device-budget"))

    def ram_bytes(self) -> int:
        return self.ram if self.ram is not None else available_ram() // 2

    def device_bytes(self, device: torch.device) -> int:
        if self.device is not None:
            return self.device
        free, _ = torch.cuda.mem_get_info(device)
        return free // 2

    def level(self, state_bytes: int, device: torch.device | str) -> Level:
        """Where states of `state_bytes` in all go for a model on `device`."""
        device = torch.device(device)
        if device.type == "cuda" and state_bytes <= self.device_bytes(device):
            return "device"
        return "ram" if state_bytes <= self.ram_bytes() else "mapped"


# Maps left for what else the process maps while a memory is mapped: libraries, allocator arenas, torch's pools.
MAP_MARGIN = 4096


def free_map_slots() -> int | None:
    """How many more memory maps this process may make: Linux's vm.max_map_count less the maps it holds; None
    where the kernel does not say."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            limit = int(f.read())
        with open("/proc/self/maps", "rb") as f:
            held = sum(1 for _ in f)
    except (OSError, ValueError):
        return None
    return limit - held


def check_map_slots(files: int, state_bytes: int) -> None:
    """ParameterError, before any is mapped, when mapping `files` more frame files (one map each) would pass the
    kernel's limit on a process's maps, where mmap fails; `state_bytes`, the states' size, is named for the
    --ram-budget that would hold them in RAM instead."""
    free = free_map_slots()
    if free is None or files <= free - MAP_MARGIN:
        return
    raise ParameterError(f"the states are memory-mapped from {files} frame files, one map each, but the kernel lets "
                         f"this process make {max(free, 0)} more (vm.max_map_count): raise it (sysctl -w "
                         f"vm.max_map_count={files + (1 << 16)}), or give a --ram-budget of at least "
                         f"{-(-state_bytes // (1 << 20))}M to keep them in RAM")


def lower(a: Level, b: Level) -> Level:
    """The leaner of two levels."""
    return a if LEVELS.index(a) >= LEVELS.index(b) else b


def next_level(current: Level | None, budget: MemoryBudget, state_bytes: int, device: torch.device | str,
               files_to_map: Callable[[Level | None], int] | None = None) -> Level:
    """The level of states of `state_bytes` in all under `budget`, never above `current` (a lineage's level only
    goes down). Where it is "mapped", `files_to_map(current)` frame files are about to be mapped: a ParameterError
    first, before anything changes, if the kernel would refuse that many maps (`check_map_slots`)."""
    level = budget.level(state_bytes, device)
    level = level if current is None else lower(current, level)
    if level == "mapped" and files_to_map is not None:
        check_map_slots(files_to_map(current), state_bytes)
    return level


def joined(parts: Sequence[Features], mapped: Sequence[str] = ()) -> Features:
    """Per-frame features joined in order: the keys in `mapped` as `PartedRows` of the parts' own tensors
    (memory-mapped ones stay so), every other key concatenated into one tensor."""
    return {key: PartedRows([p[key] for p in parts]) if key in mapped else torch.cat([p[key] for p in parts])
            for key in parts[0]}


def state_bytes_per_view(features: Features, state_keys: Sequence[str]) -> int:
    """Bytes of one view's state features."""
    return sum(features[k][0].nbytes for k in state_keys if k in features)
