"""Decoding image files into uint8 HxWx3 RGB arrays, fast and with errors that name the file.

Conversion rules, applied to whatever the file holds:
- grey (1 channel) is replicated to three channels; grey + alpha drops nothing but the alpha, as below;
- alpha is composited over black (a transparent pixel shows as black, as it would on screen);
- 16-bit samples are scaled to 8 bits by rounding x / 257 (65535 -> 255 exactly);
- floating-point samples (TIFF, EXR) are read as linear values in [0, 1], clipped and rounded.

JPEG files can be decoded at 1/2, 1/4 or 1/8 size inside libjpeg (DCT scaling), which is several times faster
than decoding at full size and resizing; `jpeg_reduction` picks the factor a cube face size allows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .errors import ImageError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")

# OpenCV's decode flag of each reduction, by name: OpenCV is imported when an image is first decoded (listing an
# episode's frames reads only their headers, with Pillow)
_REDUCED_FLAGS = {1: "IMREAD_COLOR", 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4",
                  8: "IMREAD_REDUCED_COLOR_8"}


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) in pixels from the file header, without decoding the pixels."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise ImageError(path, "file not found") from None
    except IsADirectoryError:
        raise ImageError(path, "is a folder, not an image file") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise ImageError(path, f"not a readable image ({exc.__class__.__name__}: {exc})") from None


def jpeg_reduction(width: int, face_size: int) -> int:
    """Largest decode reduction (1, 2, 4 or 8) that keeps a `width`-px equirectangular frame at or above 4 *
    face_size px wide, the width at which a 90-degree face samples it about one-to-one at its centre."""
    for factor in (8, 4, 2):
        if width // factor >= 4 * face_size:
            return factor
    return 1


def read_image(path: str | Path, reduce: int = 1) -> np.ndarray:
    """Decode `path` into a uint8 (H, W, 3) RGB array.

    reduce: 1, 2, 4 or 8; for JPEG the image is decoded at 1/reduce size by libjpeg itself, other formats are
    decoded at full size and shrunk with area averaging so that callers get the same size either way.
    Raises ImageError naming the file if it is missing, empty, not an image, or truncated.
    """
    import cv2

    path = Path(path)
    if reduce not in _REDUCED_FLAGS:
        raise ValueError(f"reduce must be one of 1, 2, 4, 8, not {reduce}")
    data = _read_bytes(path)
    kind = _sniff(data)
    _check_complete(path, data, kind)
    if kind == "jpeg":
        image = cv2.imdecode(data, getattr(cv2, _REDUCED_FLAGS[reduce]))
        if image is None:
            raise ImageError(path, "corrupt JPEG data (the decoder rejected it)")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        what = f"corrupt {kind.upper()} data" if kind != "unknown" else "not an image (unrecognised data)"
        raise ImageError(path, f"{what} (the decoder rejected it)")
    image = _to_rgb8(path, image)
    if reduce > 1:
        h, w = image.shape[:2]
        image = cv2.resize(image, (w // reduce, h // reduce), interpolation=cv2.INTER_AREA)
    return image


def write_image(path: str | Path, image: np.ndarray) -> Path:
    """Write a uint8 (H, W, 3) RGB array; the format follows the suffix (PNG, JPEG, WEBP)."""
    import cv2

    from .store import atomic_write

    path = Path(path)
    try:
        ok, data = cv2.imencode(path.suffix, cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    except cv2.error:
        ok = False
    if not ok:
        raise ImageError(path, "could not be written (unsupported suffix)")
    atomic_write(path, data.tobytes())
    return path


def _read_bytes(path: Path) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise ImageError(path, "file not found") from None
    except IsADirectoryError:
        raise ImageError(path, "is a folder, not an image file") from None
    except PermissionError:
        raise ImageError(path, "permission denied") from None
    if data.size == 0:
        raise ImageError(path, "empty file (0 bytes)")
    return data


def _sniff(data: np.ndarray) -> str:
    head = data[:12].tobytes()
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    return "unknown"


def _check_complete(path: Path, data: np.ndarray, kind: str) -> None:
    """Decoders fill a truncated file's missing rows with grey and only warn, so check the container."""
    if kind == "png" and data[-1024:].tobytes().rfind(b"IEND") == -1:
        raise ImageError(path, f"truncated PNG ({data.size} bytes, no IEND chunk at the end)")
    if kind == "webp":
        declared = int.from_bytes(data[4:8].tobytes(), "little") + 8
        if data.size < declared:
            raise ImageError(path, f"truncated WEBP ({data.size} of {declared} bytes)")
    if kind == "jpeg":
        problem = _jpeg_problem(data.tobytes())
        if problem:
            raise ImageError(path, problem)


def _jpeg_problem(buf: bytes) -> str | None:
    # Walk the marker segments to the first scan: APPn segments may hold an EXIF thumbnail with its own markers,
    # and an end-of-image marker cannot occur inside entropy-coded data (0xFF is stuffed there).
    i = 2
    while i + 4 <= len(buf):
        if buf[i] != 0xFF:
            return f"corrupt JPEG (no marker at byte {i} of the headers)"
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0xDA:
            if buf.find(b"\xff\xd9", i) == -1:
                return f"truncated JPEG ({len(buf)} bytes, no end-of-image marker after the scan data)"
            return None
        length = int.from_bytes(buf[i + 2:i + 4], "big")
        if length < 2:
            return f"corrupt JPEG (segment at byte {i} has length {length})"
        i += 2 + length
    return f"truncated JPEG ({len(buf)} bytes, ends before the scan data)"


def _to_rgb8(path: Path, image: np.ndarray) -> np.ndarray:
    import cv2

    if image.dtype == np.uint16:
        image = ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif image.dtype in (np.float32, np.float64):
        image = np.rint(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ImageError(path, f"unsupported sample type {image.dtype}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    channels = image.shape[2]
    if channels == 1:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if channels == 2:
        grey = _over_black(image[..., :1], image[..., 1:2])
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)
    if channels == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if channels == 4:
        return cv2.cvtColor(_over_black(image[..., :3], image[..., 3:4]), cv2.COLOR_BGR2RGB)
    raise ImageError(path, f"unsupported number of channels ({channels})")


def _over_black(colour: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    blended = (colour.astype(np.uint16) * alpha + 127) // 255
    return np.ascontiguousarray(blended.astype(np.uint8))
