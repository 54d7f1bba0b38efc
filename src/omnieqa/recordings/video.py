"""Equirectangular videos read through PyAV (the FFmpeg inside the `av` package decodes MP4, MOV, MKV, WEBM ...).

Frames are sampled by presentation time, never by frame count: at t = t0, t0 + 1/F, t0 + 2/F, ... (t0: the first
frame's pts) the frame on screen is the last one whose pts <= t, so a variable-frame-rate file is sampled as it
plays. A frame on screen at several grid times is taken once. Decoding streams: at most the previous decoded
frame is held, and FFmpeg's own frame and slice threads decode (`thread_type = "AUTO"`).
"""

from __future__ import annotations

import math
import struct
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..errors import EpisodeError, MissingPackageError
from .matroska import PROJECTION_TYPES, projections

Stereo = Literal["mono", "top-bottom"]
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".mkv", ".webm", ".avi")
_ASPECT_TOLERANCE = 0.01  # as episode_types.classify_frame: 3840x1920 and 3840x1922 both count as 2:1
# AVSphericalProjection (libavutil/spherical.h), the first int32 of FFmpeg's spherical side data
_PROJECTIONS = {0: "equirectangular", 1: "cubemap", 2: "equirectangular (tiled)", 3: "half equirectangular",
                4: "rectilinear", 5: "fisheye", 6: "parametric immersive"}
_EQUIRECTANGULAR = {"equirectangular", "equirectangular (tiled)"}
_EAC = "how YouTube's equi-angular cubemap EAC is stored"


@dataclass(frozen=True, eq=False)
class VideoFrame:
    """One sampled frame: its presentation time (s, and exactly in integer ns) and uint8 (H, W, 3) RGB pixels
    (the top eye of a top-bottom stereo video)."""

    timestamp: float
    ns: int
    image: np.ndarray


def _av():
    try:
        import av
    except ImportError as exc:
        raise MissingPackageError("av", "reading a video") from exc
    return av


@contextmanager
def open_video(path: Path):
    """(container, its best video stream), closed on exit; EpisodeError when FFmpeg cannot read one."""
    av = _av()
    refused = _unread_projection(path) if path.is_file() else None  # before FFmpeg: it cannot open some of them
    if refused is not None:
        raise refused
    try:
        container = av.open(str(path))
    except av.error.FFmpegError as exc:
        if _top_level_boxes(path) & {b"mdat", b"moov"} == {b"mdat"}:
            raise EpisodeError(path, "is truncated: it holds frames (an mdat box) but not the index that is written "
                                     "after them (the moov box), so no frame can be read") from None
        raise EpisodeError(path, f"cannot be read as a video ({_reason(exc)})") from None
    try:
        if not container.streams.video:
            raise EpisodeError(path, "holds no video stream")
        yield container, container.streams.video[0]
    finally:
        container.close()


def _boxes(f, start: int, end: int) -> Iterator[tuple[bytes, int, int]]:
    """(type, offset of its body, end) of each ISO BMFF box between start and end of file f (32-bit size, 4-byte
    type; size 1: a 64-bit size follows; size 0: to the end); stops at bytes that are not a box."""
    position = start
    while position + 8 <= end:
        f.seek(position)
        size, kind = struct.unpack(">I4s", f.read(8))
        body = position + 8
        if size == 1:
            size, body = struct.unpack(">Q", f.read(8))[0], body + 8
        if (size < 8 and size != 0) or not kind.isalnum():  # not a box: not an MP4 (or a damaged one)
            return
        yield kind, body, end if size == 0 else min(position + size, end)
        if size == 0:
            return
        position += size


def _top_level_boxes(path: Path) -> set[bytes]:
    """The types of an MP4/MOV file's top-level boxes; empty for a file of another kind."""
    with path.open("rb") as f:
        return {kind for kind, _, _ in _boxes(f, 0, path.stat().st_size)}


# The boxes from the file down to Google's Spherical Video V2 projection box, and the bytes between each one's
# header and its first child: stsd's version, flags and entry count; a visual sample entry (whatever its codec:
# None) has 78 bytes of fixed fields (ISO 14496-12: reserved, data reference index, picture fields).
_TO_PROJ = ((b"moov", 0), (b"trak", 0), (b"mdia", 0), (b"minf", 0), (b"stbl", 0), (b"stsd", 8), (None, 78),
            (b"sv3d", 0), (b"proj", 0))


def _sv3d_projections(path: Path) -> set[bytes]:
    """The projection boxes (b"equi", b"cbmp", b"mshp") in the `sv3d/proj` box of any track's sample entry; empty
    when the file declares none (or is not an MP4/MOV)."""
    found: set[bytes] = set()
    with path.open("rb") as f:
        def walk(start: int, end: int, depth: int) -> None:
            for kind, body, stop in list(_boxes(f, start, end)):
                if depth == len(_TO_PROJ):
                    found.add(kind)
                elif _TO_PROJ[depth][0] in (None, kind):
                    walk(body + _TO_PROJ[depth][1], stop, depth + 1)

        walk(0, path.stat().st_size, 0)
    return found - {b"prhd"}


def _unread_projection(path: Path) -> EpisodeError | None:
    """The refusal of a projection declared so that FFmpeg turns it into no side data though it is not
    equirectangular, and the file would pass as a plain video (an MP4's sv3d mesh box, a Matroska mesh), or so that
    FFmpeg cannot open the file at all (a Matroska cubemap without the 12 bytes of ProjectionPrivate that give its
    layout, an equirectangular one whose ProjectionPrivate is neither absent nor the 20 bytes of its crop bounds);
    a Matroska cubemap FFmpeg reads is refused here too, to name it before any frame is decoded. None when the file
    declares none of these."""
    if b"mshp" in _sv3d_projections(path):
        return _not_equirectangular(path, f"mesh projection (sv3d mshp, {_EAC})")
    for projection in projections(path):
        code, private = projection.type, projection.private_size
        named = f"{PROJECTION_TYPES.get(code, 'non-standard')} projection (Matroska ProjectionType {code}"
        if code == 1 and private not in (0, 20):
            return EpisodeError(path, f"declares an {named}) whose ProjectionPrivate is {private} bytes, not the 20 "
                                      "of its crop bounds, so FFmpeg cannot open it; write the file again without "
                                      "that element (e.g. export it again from the camera's software)")
        if code == 2 and private != 12:
            return EpisodeError(path, f"declares a {named}) without the 12 bytes of ProjectionPrivate that give its "
                                      "layout, so FFmpeg cannot open it; only equirectangular 360 videos can be read "
                                      "(export it as equirectangular from the camera's software)")
        if code not in (0, 1):
            return _not_equirectangular(path, named + (f", {_EAC})" if code == 3 else ")"))
    return None


def _not_equirectangular(path: Path, projection: str) -> EpisodeError:
    """The one-line refusal of a video whose spherical metadata declares `projection` ("cubemap projection")."""
    return EpisodeError(path, f"declares a {projection} in its spherical metadata; only equirectangular 360 videos "
                              "can be read (convert it, e.g. with FFmpeg's v360 filter)")


def _reason(exc) -> str:
    return getattr(exc, "strerror", None) or str(exc)


def eye_size(path: Path, width: int, height: int, stereo: Stereo) -> tuple[int, int]:
    """(width, height) of the equirectangular picture a frame of width x height holds; EpisodeError naming the
    size when it holds none (mono: 2:1; top-bottom: 1:1, the top half is the left eye)."""
    if stereo == "top-bottom":
        if abs(width / height - 1.0) > _ASPECT_TOLERANCE:
            raise EpisodeError(path, f"is {width}x{height}, not 1:1 as a top-bottom stereo 360 video must be")
        return width, height // 2
    if abs(width / height - 2.0) > 2.0 * _ASPECT_TOLERANCE:
        hint = " (a top-bottom stereo 360 video: pass --stereo top-bottom)" if abs(width / height - 1.0) <= \
            _ASPECT_TOLERANCE else ""
        raise EpisodeError(path, f"is {width}x{height}, not 2:1 as an equirectangular video must be{hint}")
    return width, height


def projection_of(side_data) -> str | None:
    """The projection named by a decoded frame's spherical side data (FFmpeg reads Google's spherical metadata,
    the MP4 `sv3d` box or the V1 XML, and Matroska's Projection into it, all but a mesh), or None when the frame has
    none."""
    av = _av()
    kind = av.sidedata.sidedata.Type.SPHERICAL
    if kind not in side_data:
        return None
    code = struct.unpack("<i", bytes(side_data[kind])[:4])[0]
    return _PROJECTIONS.get(code, f"projection #{code}")


def _check_projection(path: Path, frame) -> None:
    projection = projection_of(frame.side_data)
    if projection is not None and projection not in _EQUIRECTANGULAR:
        raise _not_equirectangular(path, f"{projection} projection")


def _declared_end(stream, container) -> float | None:
    """The end of the stream in seconds as the file's header declares it, or None."""
    if stream.duration is not None and stream.time_base is not None:
        return float((stream.start_time or 0) * stream.time_base + stream.duration * stream.time_base)
    if container.duration is not None:
        return container.duration / 1_000_000
    return None


def _frame_interval(stream) -> Fraction:
    """One frame interval (s) from the stream's average rate; 0 when it declares none."""
    rate = stream.average_rate or stream.guessed_rate
    return 1 / Fraction(rate) if rate else Fraction(0)


def describe_video(path: Path) -> dict:
    """What a video file holds: its container format, duration (s) and every stream (video: codec, size, fps,
    frame count, the declared spherical projection)."""
    with open_video(path) as (container, video):
        streams = []
        for stream in container.streams:
            entry = {"index": stream.index, "type": stream.type,
                     "codec": stream.codec_context.name if stream.codec_context else None}
            if stream.type == "video":
                rate = stream.average_rate or stream.guessed_rate
                entry.update(width=stream.codec_context.width, height=stream.codec_context.height,
                             fps=float(rate) if rate else None, frames=stream.frames or None)
            streams.append(entry)
        projection = None
        try:
            for frame in container.decode(video):
                projection = projection_of(frame.side_data) or "none declared"
                break
        except _av().error.FFmpegError:
            projection = None
        end = _declared_end(video, container)
        return {"kind": "video", "format": container.format.name, "duration_s": end, "streams": streams,
                "projection": projection}


def _sampled(frames, fps: float) -> Iterator[tuple[object, Fraction]]:
    """(decoded frame, its pts in seconds) for every decoded frame on screen at some grid time t0 + k/fps (t0: the
    first frame's pts), the frame on screen at t being the last with pts <= t. `frames`: (frame, pts in s, how
    long it is shown in s) in the order the decoder outputs them (presentation order); only the last one's showing
    time is used. Holds one frame back (bounded memory)."""
    step = 1 / Fraction(fps).limit_denominator(1_000_000)  # as iter_video_frames' grid
    previous, start, shown, grid = None, None, None, None
    for frame, t, duration in frames:
        if previous is None:
            grid = t
        elif t <= start:  # a repeated pts: the later frame replaces the earlier on screen
            pass
        elif grid < t:  # the previous frame is on screen over [start, t), which holds the grid time `grid`
            yield previous, start
            grid += step * math.ceil((t - grid) / step)  # the first grid time at or after t
        if previous is None or t >= start:
            previous, start, shown = frame, t, duration
    if previous is not None and (grid < start + shown or grid == start):
        yield previous, start


def _with_next_pts(packets, depth: int = 32) -> Iterator[tuple[object, int | None]]:
    """(packet, the smallest pts above its own among the `depth` packets before and after it in decoding order, or
    None): the pts of the frame shown next, since a decoder reorders frames by at most 16 (H.264, HEVC)."""
    ahead: deque = deque()
    behind: deque = deque(maxlen=depth)

    def next_pts(packet):
        if packet.pts is None:
            return None
        later = [q for q in (*behind, *(a.pts for a in ahead)) if q is not None and q > packet.pts]
        return min(later, default=None)

    for packet in packets:
        ahead.append(packet)
        if len(ahead) > depth:
            current = ahead.popleft()
            yield current, next_pts(current)
            behind.append(current.pts)
    while ahead:
        current = ahead.popleft()
        yield current, next_pts(current)
        behind.append(current.pts)


def _on_screen_at_grid(start: Fraction, end: Fraction, t0: Fraction, step: Fraction) -> bool:
    """Whether a grid time t0 + k * step (k >= 0) lies in [start, end)."""
    k = max(0, math.ceil((start - t0) / step))
    return t0 + k * step < end


def iter_video_frames(path: Path, fps: float = 1.0, stereo: Stereo = "mono") -> Iterator[VideoFrame]:
    """The frames of the video sampled at `fps` per second of presentation time (module docstring), in order.
    A file that ends before its header says (truncated, damaged) yields the frames before the damage, then raises
    EpisodeError saying where demuxing stopped.

    A frame that no other frame needs (a non-reference B-frame) and that is on screen at no grid time is not
    decoded at all (FFmpeg's skip_frame): the frames taken are those of decoding everything, sooner."""
    av = _av()
    with open_video(path) as (container, stream):
        stream.thread_type = "AUTO"
        context = stream.codec_context
        width, height = context.width, context.height
        eye_size(path, width, height, stereo)
        time_base, interval = stream.time_base, _frame_interval(stream)
        step = 1 / Fraction(fps).limit_denominator(1_000_000)
        state = {"last": None, "packets": 0, "error": None, "t0": None}

        def skippable(packet, next_pts) -> bool:
            if state["t0"] is None or packet.pts is None or next_pts is None:
                return False
            start, end = Fraction(packet.pts) * time_base, Fraction(next_pts) * time_base
            return start >= state["t0"] and not _on_screen_at_grid(start, end, state["t0"], step)

        def decoded():
            try:
                for packet, next_pts in _with_next_pts(container.demux(stream)):
                    if packet.pts is not None:
                        state["packets"] += 1
                        t = Fraction(packet.pts) * time_base
                        state["last"] = t if state["last"] is None else max(state["last"], t)
                    context.skip_frame = "NONREF" if skippable(packet, next_pts) else "DEFAULT"
                    for frame in stream.decode(packet):
                        if frame.pts is None:
                            continue
                        if state["t0"] is None:
                            _check_projection(path, frame)
                            state["t0"] = Fraction(frame.pts) * time_base
                        yield (frame, Fraction(frame.pts) * time_base,
                               Fraction(frame.duration) * time_base if frame.duration else interval)
            except av.error.FFmpegError as exc:
                state["error"] = _reason(exc)

        for frame, t in _sampled(decoded(), fps):
            image = frame.to_ndarray(format="rgb24")
            if stereo == "top-bottom":
                image = np.ascontiguousarray(image[: height // 2])
            yield VideoFrame(timestamp=float(t), ns=round(t * 10**9), image=image)
        end = _declared_end(stream, container)
        last = state["last"]
        short = end is not None and last is not None and float(last + 2 * interval) + 0.05 < end
        if state["error"] or short or state["t0"] is None:
            where = (f"demuxing stopped at t={float(last):.3f} s after {state['packets']} frames"
                     if last is not None else "no frame could be read")
            declared = f" of the {end:.3f} s its header declares" if end is not None else ""
            cause = f" ({state['error']})" if state["error"] else ""
            raise EpisodeError(path, f"is truncated or damaged: {where}{declared}{cause}")
