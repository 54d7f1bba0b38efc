"""The spherical projection a Matroska/WebM file declares, read from its EBML element tree ourselves.

FFmpeg's Matroska demuxer (8.1, inside PyAV 18) turns only the equirectangular and cubemap ProjectionTypes into
spherical side data; a mesh projection (how YouTube stores its equi-angular cubemap, EAC) it drops, so such a file
would play as a plain video, and a cubemap without the ProjectionPrivate that gives its layout it refuses to open
at all. The projection sits in Segment > Tracks > TrackEntry > Video > Projection > ProjectionType, beside
ProjectionPrivate (Matroska, RFC 9559; Projection is from Google's Spherical Video V2). Writers put Tracks before
the first Cluster (a player needs the tracks before their frames), so reading stops there, before any frame data;
a file whose Tracks come later is read where a SeekHead before the first Cluster says they are (RFC 9559 lets a
writer place Tracks anywhere in the Segment, with a SeekHead entry to find them; a second SeekHead that the first
points at is not followed).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

EBML, SEGMENT, CLUSTER = 0x1A45DFA3, 0x18538067, 0x1F43B675
SEEK_HEAD, SEEK, SEEK_ID, SEEK_POSITION = 0x114D9B74, 0x4DBB, 0x53AB, 0x53AC
TRACKS, TRACK_ENTRY, VIDEO, PROJECTION = 0x1654AE6B, 0xAE, 0xE0, 0x7670
PROJECTION_TYPE, PROJECTION_PRIVATE = 0x7671, 0x7672
# ProjectionType's values (the spec's enumeration; 0, "rectangular", is also its default: no 360 projection)
PROJECTION_TYPES = {0: "rectangular", 1: "equirectangular", 2: "cubemap", 3: "mesh"}
# the master elements from Tracks down to Projection; the others' bodies are skipped unread
_PATH = (TRACK_ENTRY, VIDEO, PROJECTION)


@dataclass(frozen=True)
class Projection:
    """A video track's Projection element: its ProjectionType (0 when it has none, the spec's default) and the
    size in bytes of its ProjectionPrivate (0 when it has none)."""

    type: int
    private_size: int = 0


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


def _uint(f: BinaryIO, body: int, stop: int) -> int:
    f.seek(body)
    return int.from_bytes(f.read(stop - body), "big")


def _projection(f: BinaryIO, start: int, end: int) -> Projection:
    fields = {element: (body, stop) for element, body, stop in elements(f, start, end)}
    code = _uint(f, *fields[PROJECTION_TYPE]) if PROJECTION_TYPE in fields else 0
    body, stop = fields.get(PROJECTION_PRIVATE, (0, 0))
    return Projection(code, stop - body)


def _tracks(f: BinaryIO, start: int, end: int, depth: int = 0) -> list[Projection]:
    """The Projection of each video track in the Tracks element whose body is f[start:end]."""
    found = []
    for element, body, stop in elements(f, start, end):  # lazy: each step seeks to its own offset
        if element == _PATH[depth]:
            found += [_projection(f, body, stop)] if depth == len(_PATH) - 1 else _tracks(f, body, stop, depth + 1)
    return found


def _seeks(f: BinaryIO, start: int, end: int, segment: int) -> dict[int, int]:
    """{element id: its offset in the file} of the Seek entries of the SeekHead f[start:end]; SeekPosition counts
    from `segment`, the offset of its Segment's body."""
    found = {}
    for element, body, stop in elements(f, start, end):
        if element == SEEK:
            fields = {child: (b, s) for child, b, s in elements(f, body, stop)}
            if SEEK_ID in fields and SEEK_POSITION in fields:
                found[_uint(f, *fields[SEEK_ID])] = segment + _uint(f, *fields[SEEK_POSITION])
    return found


def _segment(f: BinaryIO, start: int, end: int) -> list[Projection]:
    """The projections of the Segment whose body is f[start:end]: from its Tracks before the first Cluster, else
    from the Tracks that a SeekHead met before it points at."""
    seeks: dict[int, int] = {}
    for element, body, stop in elements(f, start, end):
        if element == TRACKS:
            return _tracks(f, body, stop)
        if element == SEEK_HEAD:
            seeks.update(_seeks(f, body, stop, start))
        elif element == CLUSTER:  # the rest is frames, and Tracks (if any) only where a SeekHead says
            break
    where = seeks.get(TRACKS)
    found = next(elements(f, where, end), None) if where is not None and start <= where < end else None
    return _tracks(f, found[1], found[2]) if found is not None and found[0] == TRACKS else []


def projections(path: Path) -> list[Projection]:
    """The Projection of each video track of a Matroska/WebM file that declares one, in track order; empty for a
    file of another kind (no EBML header) or one that declares none."""
    with path.open("rb") as f:
        size = path.stat().st_size
        header = next(elements(f, 0, size), None)
        if header is None or header[0] != EBML:
            return []
        return [p for element, body, stop in elements(f, header[2], size) if element == SEGMENT
                for p in _segment(f, body, stop)]
