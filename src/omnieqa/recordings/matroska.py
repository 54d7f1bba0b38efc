"""The spherical projection a Matroska/WebM file declares, read from its EBML element tree ourselves.

FFmpeg's Matroska demuxer (8.1, inside PyAV 18) turns only the equirectangular and cubemap ProjectionTypes into
spherical side data; a mesh projection (how YouTube stores its equi-angular cubemap, EAC) it drops, so such a file
would play as a plain video. The projection sits in Segment > Tracks > TrackEntry > Video > Projection >
ProjectionType (Matroska, RFC 9559; Projection is from Google's Spherical Video V2). Writers put Tracks before the
first Cluster (a player needs the tracks before their frames), so reading stops there, before any frame data; a
file whose Tracks come later declares nothing to this reader (FFmpeg's own reading still counts).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

EBML, SEGMENT, CLUSTER = 0x1A45DFA3, 0x18538067, 0x1F43B675
TRACKS, TRACK_ENTRY, VIDEO, PROJECTION, PROJECTION_TYPE = 0x1654AE6B, 0xAE, 0xE0, 0x7670, 0x7671
# ProjectionType's values (the spec's enumeration; 0, "rectangular", is also its default: no 360 projection)
PROJECTION_TYPES = {0: "rectangular", 1: "equirectangular", 2: "cubemap", 3: "mesh"}
# the master elements on the way from the file to ProjectionType; the others' bodies are skipped unread
_PATH = (SEGMENT, TRACKS, TRACK_ENTRY, VIDEO, PROJECTION)


def _vint(f: BinaryIO) -> tuple[int, int, bool] | None:
    """(value with its length marker bit cleared, the marker-kept value, all value bits set) of the EBML variable
    length integer at f's position; None at the end of the file or at a byte that starts none (0x00)."""
    first = f.read(1)
    if not first or first[0] == 0:
        return None
    length = 9 - first[0].bit_length()  # the count of leading zero bits, plus one
    rest = f.read(length - 1)
    if len(rest) < length - 1:
        return None
    raw = int.from_bytes(first + rest, "big")
    value = raw & ((1 << (7 * length)) - 1)
    return value, raw, value == (1 << (7 * length)) - 1


def elements(f: BinaryIO, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(id, offset of its body, end of its body) of each EBML element between byte offsets start and end of f. An
    element of unknown size (all size bits set, as a live-written Segment or Cluster has) runs to `end`, its
    parent's end, and one that overruns its parent is cut at the parent's end (a truncated file); the walk stops
    at bytes that are no element header (a damaged file)."""
    position = start
    while position < end:
        f.seek(position)
        element, size = _vint(f), _vint(f)
        if element is None or size is None:
            return
        body = f.tell()
        stop = end if size[2] else min(body + size[0], end)  # a truncated file's Segment ends where the file does
        yield element[1], body, stop
        position = stop


def projection_types(path: Path) -> list[int]:
    """The ProjectionType declared by each video track of a Matroska/WebM file that declares one, in track order;
    empty for a file of another kind (no EBML header) or one that declares none."""
    found: list[int] = []
    with path.open("rb") as f:
        size = path.stat().st_size
        header = next(elements(f, 0, size), None)
        if header is None or header[0] != EBML:
            return found

        def walk(start: int, end: int, depth: int) -> None:
            for element, body, stop in elements(f, start, end):  # lazy: each step seeks to its own offset
                if element == CLUSTER:  # Tracks precede the first Cluster: the rest is frames
                    return
                if depth == len(_PATH) and element == PROJECTION_TYPE:
                    f.seek(body)
                    found.append(int.from_bytes(f.read(stop - body), "big"))
                elif depth < len(_PATH) and element == _PATH[depth]:
                    walk(body, stop, depth + 1)

        walk(header[2], size, 0)
    return found
