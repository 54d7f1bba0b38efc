"""A contact sheet: one row per frame, its equirectangular thumbnail then its views (six cube faces or any
layout's), labelled."""

from __future__ import annotations

import cv2
import numpy as np

_GAP = 4
_LABEL_H = 18
_BACKGROUND = 24
_TEXT = (235, 235, 235)


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    strip = np.full((_LABEL_H, tile.shape[1], 3), _BACKGROUND, np.uint8)
    cv2.putText(strip, text, (3, _LABEL_H - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _TEXT, 1, cv2.LINE_AA)
    return np.concatenate([strip, tile], axis=0)


def _hstack(tiles: list[np.ndarray]) -> np.ndarray:
    gap = np.full((tiles[0].shape[0], _GAP, 3), _BACKGROUND, np.uint8)
    parts = []
    for tile in tiles:
        parts += [tile, gap]
    return np.concatenate(parts[:-1], axis=1)


def contact_sheet_row(frame_label: str, frame: np.ndarray, views: dict[str, np.ndarray], tile: int = 128) -> np.ndarray:
    """One uint8 RGB row: the frame (2 tile x tile) and its views (tile x tile each, in the dict's order), each
    under its label (the view's name)."""
    thumb = cv2.resize(frame, (2 * tile, tile), interpolation=cv2.INTER_AREA)
    tiles = [_label(thumb, frame_label)]
    for name, pixels in views.items():
        tiles.append(_label(cv2.resize(pixels, (tile, tile), interpolation=cv2.INTER_AREA), name))
    return _hstack(tiles)


def assemble_sheet(rows: list[np.ndarray], title: str) -> np.ndarray:
    """Stack rows under a title bar; rows must share a width."""
    if not rows:
        raise ValueError("a contact sheet needs at least one row")
    width = rows[0].shape[1] + 2 * _GAP
    bar = np.full((28, width, 3), _BACKGROUND, np.uint8)
    cv2.putText(bar, title, (_GAP, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, _TEXT, 1, cv2.LINE_AA)
    parts = [bar]
    for row in rows:
        parts.append(np.pad(row, ((0, _GAP), (_GAP, _GAP), (0, 0)), constant_values=_BACKGROUND))
    return np.concatenate(parts, axis=0)
