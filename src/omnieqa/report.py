"""The selection report: what was chosen for a question, where each view looks, and why.

`write_selection_report(out, ...)` writes into `out` (replacing an earlier report's files there):
- `selection.json` (the `--json` object, with all candidates);
- `view_01_000123_front.png` ...: the selected views at answer resolution, in selection order;
- `where_01_000123_front.png` ...: each selected view's footprint on a thumbnail of its 360-degree frame;
- `scores.png`: the distribution of relevance over all candidates, gamma and the chosen ones marked;
- `timeline.png`: relevance of every candidate over the episode (by frame), the chosen ones numbered;
- `report.html`: all of it on one page that references only these files, so it opens offline.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .episode import Episode
from .images import write_image
from .layouts import parse_view_name
from .projection import in_view
from .projection.geometry import equirect_directions
from .views import CandidateView, read_frame

THUMB_W = 512
_HIGHLIGHT = np.array([255, 196, 0], np.float32)


def footprint_mask(face: str | None, height: int, width: int) -> np.ndarray:
    """(height, width) bool: the pixels of an equirectangular image that a view (a cube face or any view named
    as in `omnieqa.layouts`) shows; all of them for None (a whole frame)."""
    if face is None:
        return np.ones((height, width), bool)
    directions = equirect_directions(height, width).reshape(-1, 3)
    return in_view(directions, *parse_view_name(face).angles).reshape(height, width)


def footprint_thumbnail(frame_rgb: np.ndarray, face: str | None, width: int = THUMB_W) -> np.ndarray:
    """A thumbnail of the frame with the view's footprint tinted and outlined."""
    height = max(1, round(width * frame_rgb.shape[0] / frame_rgb.shape[1]))
    thumb = cv2.resize(frame_rgb, (width, height), interpolation=cv2.INTER_AREA)
    if face is None:
        cv2.rectangle(thumb, (1, 1), (width - 2, height - 2), _HIGHLIGHT.tolist(), 3)
        return thumb
    mask = footprint_mask(face, height, width)
    dimmed = (thumb.astype(np.float32) * 0.45).astype(np.uint8)
    out = np.where(mask[..., None], thumb, dimmed)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, _HIGHLIGHT.tolist(), 2)
    return np.ascontiguousarray(out)


def _figure(width_in: float = 8.0, height_in: float = 3.2):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")
    return fig, fig.add_subplot()


def score_distribution_plot(path: Path, relevance: np.ndarray, chosen: Sequence[int], label: str,
                            gamma: float | None) -> Path:
    fig, ax = _figure()
    ax.hist(relevance, bins=min(60, max(10, relevance.size // 8)), color="#8aa4c8", edgecolor="white")
    if gamma is not None:
        ax.axvline(gamma, color="#c0392b", linestyle="--", label=f"gamma = {gamma:g}")
    ymax = ax.get_ylim()[1]
    for rank, i in enumerate(chosen, 1):
        ax.plot([relevance[i]], [ymax * 0.92], marker="v", color="#e67e22", markersize=9)
        ax.annotate(str(rank), (relevance[i], ymax * 0.95), ha="center", fontsize=8)
    ax.plot([], [], marker="v", color="#e67e22", linestyle="none", label="selected (rank)")
    ax.set_xlabel(label)
    ax.set_ylabel("candidate views")
    ax.legend(loc="upper right", fontsize=8)
    fig.savefig(path)
    return path


def timeline_plot(path: Path, views: Sequence[CandidateView], relevance: np.ndarray, chosen: Sequence[int],
                  label: str, gamma: float | None) -> Path:
    fig, ax = _figure(9.0, 3.2)
    frames = np.array([v.frame for v in views])
    names = [v.face or "frame" for v in views]
    for name in dict.fromkeys(names):
        sel = np.array([n == name for n in names])
        ax.plot(frames[sel], relevance[sel], marker="o", markersize=3, linestyle="none", label=name, alpha=0.8)
    if gamma is not None:
        ax.axhline(gamma, color="#c0392b", linestyle="--", linewidth=1)
    for rank, i in enumerate(chosen, 1):
        ax.plot(frames[i], relevance[i], marker="o", markersize=11, markerfacecolor="none", color="#e67e22")
        ax.annotate(str(rank), (frames[i], relevance[i]), xytext=(5, 5), textcoords="offset points", fontsize=8)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("frame (time order)")
    ax.set_ylabel(label)
    ax.margins(y=0.15)
    fig.legend(loc="outside upper center", fontsize=7, ncol=7, frameon=False)
    fig.savefig(path)
    return path


def write_selection_report(out: str | Path, episode: Episode, result, pixels: Sequence[np.ndarray],
                           model_spec: str | None, gamma: float | None = None,
                           extra: dict | None = None) -> Path:
    """Write the report described in the module docstring; returns the path of report.html.

    result: a `pipeline.SelectionResult`; pixels: its selected views in selection order.
    extra: more rows for the summary table (e.g. the answer).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("view_[0-9][0-9]_*.png"), *out.glob("where_[0-9][0-9]_*.png")]:
        stale.unlink()  # an earlier report's views: left there, the folder would mix two selections
    payload = result.to_json(candidates=True)
    if extra:
        payload.update(extra)
    (out / "selection.json").write_text(json.dumps(payload, indent=2) + "\n")
    by_index = {f.index: f for f in episode.frames}
    cards = []
    for rank, (view, image) in enumerate(zip(result.selected, pixels), 1):
        stem = f"{rank:02d}_{view.id.replace('/', '_')}"
        write_image(out / f"view_{stem}.png", image)
        frame = by_index[view.frame]
        write_image(out / f"where_{stem}.png", footprint_thumbnail(read_frame(frame, THUMB_W // 4), view.face))
        i = result.selection.indices[rank - 1]
        numbers = []
        if result.score is not None:
            numbers.append(f"score {result.score[i]:.4f}")
        if result.probability is not None:
            numbers.append(f"probability {result.probability[i]:.4f}")
        cards.append(f"""<div class="card"><div class="rank">{rank}</div>
<img class="view" src="view_{stem}.png" alt="{view.id}">
<div class="meta"><b>{view.id}</b> &middot; {html.escape(frame.path.name)}<br>{' &middot; '.join(numbers)}</div>
<img class="where" src="where_{stem}.png" alt="where {view.id} looks in its frame"></div>""")
    plots = ""
    if result.relevance is not None:
        label = "match probability" if result.relevance_on == "probability" else "relevance score"
        score_distribution_plot(out / "scores.png", result.relevance, result.selection.indices, label, gamma)
        timeline_plot(out / "timeline.png", result.views, result.relevance, result.selection.indices, label, gamma)
        plots = """<h2>Relevance of every candidate</h2><img class="plot" src="scores.png" alt="score distribution">
<img class="plot" src="timeline.png" alt="scores over the episode">"""
    rows = {"episode": f"{episode.name} ({len(episode)} frames, {len(result.views)} candidate views)",
            "method": result.method, "relevance model": model_spec or "none", "k": result.k,
            "fallback": result.selection.fallback or "none",
            **{key: value for key, value in (extra or {}).items() if isinstance(value, (str, int, float))}}
    table = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in rows.items())
    seconds = " &middot; ".join(f"{k} {v:.3f} s" for k, v in result.seconds.items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>omnieqa: {html.escape(result.question)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 24px; background: #fafafa; color: #222; }}
h1 {{ font-size: 1.4em; }} table {{ border-collapse: collapse; margin-bottom: 16px; }}
th {{ text-align: left; padding: 2px 12px 2px 0; color: #555; font-weight: 600; }}
.cards {{ display: flex; flex-wrap: wrap; gap: 16px; }}
.card {{ background: white; border: 1px solid #ddd; border-radius: 6px; padding: 8px; width: 420px; position: relative; }}
.rank {{ position: absolute; top: 12px; left: 12px; background: #e67e22; color: white; border-radius: 50%;
        width: 28px; height: 28px; text-align: center; line-height: 28px; font-weight: bold; }}
.view {{ width: 420px; height: auto; display: block; }} .where {{ width: 420px; margin-top: 6px; }}
.meta {{ font-size: 0.9em; margin-top: 4px; }} .plot {{ max-width: 100%; display: block; margin: 8px 0; }}
.seconds {{ color: #777; font-size: 0.85em; }}
</style></head><body>
<h1>{html.escape(result.question)}</h1>
<table>{table}</table>
<h2>Selected views, in selection order</h2>
<div class="cards">{''.join(cards)}</div>
{plots}
<p class="seconds">{seconds}</p>
</body></html>
"""
    path = out / "report.html"
    path.write_text(page)
    return path
