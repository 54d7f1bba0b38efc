"""The selection report: what was chosen for a question, where each view looks, and why.

`write_selection_report(out, ...)` writes into `out` (replacing an earlier report's files there):
- `selection.json` (the `--json` object, with all candidates, the resolved configuration it was made with and
  the explanation of each choice: `SelectionResult.to_json`);
- `view_01_000123_front.png` ...: the selected views at answer resolution, in selection order;
- `where_01_000123_front.png` ...: each selected view's footprint on a thumbnail of its 360-degree frame;
- `scores.png`: the distribution of relevance over all candidates, gamma and the chosen ones marked;
- `timeline.png`: relevance of every candidate over the episode (by frame), the chosen ones numbered; past
  `SUMMARY_ABOVE` candidates both plots summarise (per-bin lines and a band, counts on a log scale) rather than
  draw a mark per view, and report.html holds nothing per candidate, so neither grows with the episode;
- `report.html`: all of it on one page that references only these files, so it opens offline: the settings
  (gamma and tau among them), each view with its scores, whether it passed gamma, its largest cosine to the views
  chosen before it and how many candidates tau turned away as too like it, and what the scores mean.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .episode import Episode
from .errors import counted
from .images import write_image
from .store import atomic_write, new_figure, save_figure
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


SUMMARY_ABOVE = 2000  # candidate views past which the plots summarise: one mark each was a smear of colour
TIME_BINS = 200       # the summary timeline's most bins: about 4 px each on its axes
MAX_GROUPS = 8        # face groups the summary draws a line each for; more are pooled into one
_LABEL_GAP = 0.012    # ranks whose relevance lies closer than this share of the axis share one label
_TIMELINE_GAP = 0.05  # the same on the timeline's vertical axis, where an 8 pt label is about 5% of its height


def score_distribution_figure(relevance: np.ndarray, chosen: Sequence[int], label: str, gamma: float | None):
    """The histogram of (N,) relevance with gamma's line and a numbered marker above each chosen candidate (in
    selection order), as a matplotlib Figure. The legend sits above the axes: inside them it covered the markers
    of the most relevant views, which are the chosen ones. Past `SUMMARY_ABOVE` candidates the counts are on a
    log scale, so the few views above gamma still show beside the many below; ranks of near-equal relevance share
    one label ("1,3"). Views without a score (-inf: outside a shortlist) are counted in the axis label."""
    fig, ax = new_figure(8.0, 3.2)
    finite = relevance[np.isfinite(relevance)]
    ax.hist(finite, bins=min(60, max(10, finite.size // 8)), color="#8aa4c8", edgecolor="white")
    if relevance.size > SUMMARY_ABOVE:
        ax.set_yscale("log")
    if gamma is not None:
        ax.axvline(gamma, color="#c0392b", linestyle="--", label=f"gamma = {gamma:g}")
    top = ax.get_xaxis_transform()  # x in data, y in axes fractions: the same place on a linear or log scale
    for i in chosen:
        ax.plot([relevance[i]], [0.92], marker="v", color="#e67e22", markersize=9, transform=top)
    for x, text in rank_labels(relevance[list(chosen)], _label_gap(finite, _LABEL_GAP)):
        ax.annotate(text, (x, 0.95), xycoords=top, ha="center", fontsize=8)
    ax.plot([], [], marker="v", color="#e67e22", linestyle="none", label="selected (rank)")
    unscored = relevance.size - finite.size
    ax.set_xlabel(label + (f" ({counted(unscored, 'view')} without a score left out)" if unscored else ""))
    ax.set_ylabel("candidate views" + (" (log scale)" if relevance.size > SUMMARY_ABOVE else ""))
    fig.legend(loc="outside upper center", fontsize=8, ncol=2, frameon=False)
    return fig


def _label_gap(finite: np.ndarray, share: float) -> float:
    """`share` of the span of the (finite) relevance values an axis shows: closer ranks share a label."""
    return share * ((float(np.ptp(finite)) if finite.size else 0.0) or 1.0)


def rank_labels(values: np.ndarray, gap: float, ranks: Sequence[int] | None = None) -> list[tuple[float, str]]:
    """The labels of ranked marks at (K,) `values` (rank `ranks[j]`, default j + 1, at values[j]): marks closer
    than `gap` to the previous one in value order share one label at their first mark, ranks joined by commas."""
    ranks = list(range(1, len(values) + 1)) if ranks is None else list(ranks)
    labels: list[tuple[float, list[int]]] = []
    last = None
    for i in np.argsort(values, kind="stable"):
        if last is not None and values[i] - last < gap:
            labels[-1][1].append(ranks[i])
        else:
            labels.append((float(values[i]), [ranks[i]]))
        last = values[i]
    return [(x, ",".join(map(str, sorted(shared)))) for x, shared in labels]


def score_distribution_plot(path: Path, relevance: np.ndarray, chosen: Sequence[int], label: str,
                            gamma: float | None) -> Path:
    """`score_distribution_figure` saved as a PNG at `path`."""
    return save_figure(score_distribution_figure(relevance, chosen, label, gamma), path)


@dataclass(frozen=True)
class TimeBins:
    """Relevance summarised over bins of frames: bin j holds the views of frames edges[j] <= frame < edges[j+1].
    count (B,) views per bin; max and median (B,) their relevance's, NaN where a bin is empty."""

    edges: np.ndarray
    count: np.ndarray
    max: np.ndarray
    median: np.ndarray


def frame_bin_edges(frames: np.ndarray, bins: int = TIME_BINS) -> np.ndarray:
    """(B + 1,) int edges of at most `bins` bins of whole frames, of equal width, covering (N,) `frames`."""
    lo, span = int(frames.min()), int(frames.max() - frames.min()) + 1
    width = -(-span // bins)
    return lo + width * np.arange(-(-span // width) + 1)


def time_bins(frames: np.ndarray, relevance: np.ndarray, edges: np.ndarray) -> TimeBins:
    """Bin (N,) views by their frame into `edges` (increasing, covering every frame) and summarise each bin's
    relevance. One sort: within a bin sorted by relevance, the max is its last value and the median its middle."""
    which = np.searchsorted(edges, frames, side="right") - 1
    values = relevance[np.lexsort((relevance, which))]
    count = np.bincount(which, minlength=len(edges) - 1)
    start = np.cumsum(count) - count
    full = count > 0
    peak, median = np.full(count.shape, np.nan), np.full(count.shape, np.nan)
    peak[full] = values[start[full] + count[full] - 1]
    median[full] = (values[start[full] + (count[full] - 1) // 2] + values[start[full] + count[full] // 2]) / 2
    return TimeBins(edges, count, peak, median)


def _steps(values: np.ndarray) -> np.ndarray:
    """(B,) per-bin values as (B + 1,) y values for a step plot over the bins' edges ("steps-post")."""
    return np.append(values, values[-1])


def _timeline_summary(ax, frames: np.ndarray, names: np.ndarray, relevance: np.ndarray) -> int:
    """Draws per-bin relevance instead of a mark per view: the band from median to max of all views, and each
    face group's max as a line (one pooled line past `MAX_GROUPS` groups: more lines would not be told apart).
    Views without a score (-inf: outside a shortlist) are left out, as the marks leave them. Returns the bins'
    width in frames."""
    scored = np.isfinite(relevance)
    frames, names, relevance = frames[scored], names[scored], relevance[scored]
    edges = frame_bin_edges(frames)
    pooled = time_bins(frames, relevance, edges)
    ax.fill_between(edges, _steps(pooled.median), _steps(pooled.max), step="post", color="#c8c8c8", linewidth=0,
                    label="all views: median to max")
    groups = list(dict.fromkeys(names))
    for name in groups if len(groups) <= MAX_GROUPS else [None]:
        peak = pooled.max if name is None else time_bins(frames[names == name], relevance[names == name], edges).max
        ax.plot(edges, _steps(peak), drawstyle="steps-post", linewidth=1.2, label=f"{name or 'all views'}: max")
    return int(edges[1] - edges[0])


def timeline_figure(views: Sequence[CandidateView], relevance: np.ndarray, chosen: Sequence[int], label: str,
                    gamma: float | None):
    """Relevance of every candidate over the episode, by frame and face group, gamma's line and the chosen ones
    ringed and numbered, as a matplotlib Figure. Past `MAX_GROUPS` face groups (`ring:126`) one colour for all:
    a legend entry each had squeezed the axes to nothing. Past `SUMMARY_ABOVE` candidates, per-bin summaries
    (`_timeline_summary`) instead of a mark per view; the chosen ones are still drawn one by one."""
    fig, ax = new_figure(9.0, 3.2)
    frames = np.array([v.frame for v in views])
    names = np.array([v.face or "frame" for v in views])
    xlabel = "frame (time order)"
    if len(views) > SUMMARY_ABOVE:
        xlabel += f", bins of {counted(_timeline_summary(ax, frames, names, relevance), 'frame')}"
    else:
        groups = list(dict.fromkeys(names))
        for name in groups if len(groups) <= MAX_GROUPS else [None]:
            sel = names == name if name is not None else slice(None)
            ax.plot(frames[sel], relevance[sel], marker="o", markersize=3, linestyle="none", alpha=0.8,
                    label=name or f"views of {len(groups)} face groups")
    if gamma is not None:
        ax.axhline(gamma, color="#c0392b", linestyle="--", linewidth=1)
    for i in chosen:
        ax.plot(frames[i], relevance[i], marker="o", markersize=11, markerfacecolor="none", color="#e67e22")
    gap = _label_gap(relevance[np.isfinite(relevance)], _TIMELINE_GAP)
    for frame in dict.fromkeys(frames[list(chosen)].tolist()):  # ranks ringed at one frame and relevance share a label
        at = [j for j, i in enumerate(chosen) if frames[i] == frame]
        for y, text in rank_labels(relevance[[chosen[j] for j in at]], gap, [j + 1 for j in at]):
            ax.annotate(text, (frame, y), xytext=(5, 5), textcoords="offset points", fontsize=8)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(label)
    ax.margins(y=0.15)
    fig.legend(loc="outside upper center", fontsize=7, ncol=7, frameon=False)
    return fig


def timeline_plot(path: Path, views: Sequence[CandidateView], relevance: np.ndarray, chosen: Sequence[int],
                  label: str, gamma: float | None) -> Path:
    """`timeline_figure` saved as a PNG at `path`."""
    return save_figure(timeline_figure(views, relevance, chosen, label, gamma), path)


# what a model's raw score is (`Scores.score`), by the kind its description names
RAW_SCORES = {
    "blip2": "BLIP-2's image-text matching logit difference, match minus mismatch (unbounded; 0 is even odds)",
    "lite": "how much more the view shows the question's ImageNet labels than a typical view does (a geometric "
            "lift; 1 is typical)",
    "clip": "the cosine of the view's and the question's CLIP embeddings, in [-1, 1]",
    "siglip": "the cosine of the view's and the question's SigLIP embeddings, in [-1, 1]",
    "caption": "the MiniLM cosine of the view's caption and the question, in [-1, 1]",
}
PROBABILITY = ("the match probability, in [0, 1]: how likely the view shows what the question asks about, on "
               "BLIP-2's scale (lite's and CLIP's scores are calibrated to it)")


def _header_rows(episode: Episode, result, config: dict, explanation: dict | None) -> dict:
    """The summary table's rows: the episode and everything the selection was made with."""
    method, model = config["method"], config["model"]
    selector = method["selector"]
    rows = {"episode": f"{episode.name} ({counted(len(episode), 'frame')}, "
                       f"{counted(len(result.views), 'candidate view')})",
            "method": result.method,
            "relevance model": f"{model['spec']} (description key {model['description_key']})" if model else "none",
            "candidates": method["candidates"], "face size": "whole frames" if method["face_size"] is None
            else f"{method['face_size']} px", "interpolation": method["interpolation"], "k": result.k,
            "selector": selector["name"]}
    if selector["name"] == "dags":
        on = result.relevance_on or selector["threshold_on"]
        rows["gamma"] = f"{selector['gamma']:g} (on the {'match probability' if on == 'probability' else 'raw score'})"
    if selector["name"] == "dags" or method["refine"] is not None:
        rows["tau"] = f"{selector['tau']:g} (cosine similarity)"
    if selector["name"] == "mmr":
        rows["lambda"] = f"{selector['lam']:g} ({selector['similarity']})"
    if explanation is not None and selector["name"] == "dags":
        rows["rejected by tau"] = counted(len(explanation["rejected_by_tau"]), "candidate")
    if method["refine"] is not None:
        rows["refinement"] = ", ".join(f"{key} {value}" for key, value in method["refine"].items())
    if config["keep"] is not None:
        rows["memory keeps"] = config["keep"]
    rows["fallback"] = result.selection.fallback or "none"
    return rows


def _why(row: dict | None, gamma: float | None) -> list[str]:
    """The lines of a card that say why its (chosen) view was chosen: `row` is its `explanation` row. Each number
    is in a span named by its class, so a reader (or a test) can find it."""
    if row is None:
        return []
    lines = []
    if row["passed_gamma"] is not None:
        verdict = "passed gamma" if row["passed_gamma"] else "below gamma (a fallback took it)"
        lines.append(f'<span class="gamma-verdict">{verdict}</span>: relevance <span class="relevance">'
                     f'{row["relevance"]:.4f}</span> {"&ge;" if row["passed_gamma"] else "&lt;"} {gamma:g}')
    if row["max_cosine_to_earlier"] is None:
        lines.append("the first view chosen")
    else:
        lines.append(f'max cosine to earlier views <span class="max-cosine">{row["max_cosine_to_earlier"]:.4f}'
                     f'</span> ({html.escape(row["most_similar_earlier"])})')
    if gamma is not None:
        lines.append(f'tau turned away <span class="rejected-by-tau">{row["rejected_by_tau"]}</span> '
                     f'{"candidate" if row["rejected_by_tau"] == 1 else "candidates"} as too like it')
    return lines


def write_selection_report(out: str | Path, episode: Episode, result, pixels: Sequence[np.ndarray],
                           extra: dict | None = None) -> Path:
    """Write the report described in the module docstring; returns the path of report.html.

    result: a `pipeline.SelectionResult` with its `config`; pixels: its selected views in selection order.
    extra: more rows for the summary table (e.g. the answer).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("view_[0-9][0-9]_*.png"), *out.glob("where_[0-9][0-9]_*.png")]:
        stale.unlink()  # an earlier report's views: left there, the folder would mix two selections
    payload = result.to_json(candidates=True)
    if extra:
        payload.update(extra)
    atomic_write(out / "selection.json", (json.dumps(payload, indent=2) + "\n").encode())
    explanation = payload.get("explanation")  # about the selector's choice: refined views name their origin
    gamma = None if explanation is None else explanation["gamma"]
    by_index = {f.index: f for f in episode.frames}
    cards = [_card(out, rank, view, by_index[view.frame], image, row, explanation, gamma)
             for rank, (view, image, row) in enumerate(zip(result.selected, pixels, payload["selected"]), 1)]
    plots, legend = _plots(out, result, gamma) if result.relevance is not None else ("", "")
    rows = {**_header_rows(episode, result, result.config, explanation),
            **{key: value for key, value in (extra or {}).items() if isinstance(value, (str, int, float))}}
    path = out / "report.html"
    atomic_write(path, _page(result, rows, legend, cards, plots).encode())
    return path


def _card(out: Path, rank: int, view: CandidateView, frame, image: np.ndarray, row: dict,
          explanation: dict | None, gamma: float | None) -> str:
    """One selected view's card (HTML): writes its view and footprint PNGs into `out`; `row` is its row of
    `selected` in the `--json` object, `image` its pixels (H, W, 3 uint8)."""
    stem = f"{rank:02d}_{view.id.replace('/', '_')}"
    write_image(out / f"view_{stem}.png", image)
    write_image(out / f"where_{stem}.png", footprint_thumbnail(read_frame(frame, THUMB_W // 4), view.face))
    numbers = [f'<span class="{key}">{key} {row[key]:.4f}</span>' for key in ("score", "probability")
               if row[key] is not None]
    lines = [" &middot; ".join(numbers)] if numbers else []
    if "refined_from" in row:
        lines.append(f"refined from {html.escape(row['refined_from'])} (what follows is about that view)")
    origin = row.get("refined_from", row["view"])  # the selector chose the candidate a view was refined from
    chosen = explanation and next((c for c in explanation["chosen"] if c["view"] == origin), None)
    if explanation and chosen is None:
        lines.append("took a slot that refinement freed by merging two views (the next candidate by relevance)")
    lines += _why(chosen, gamma)
    return f"""<div class="card" data-view="{view.id}"><div class="rank">{rank}</div>
<img class="view" src="view_{stem}.png" alt="{view.id}">
<div class="meta"><b>{view.id}</b> &middot; {html.escape(frame.path.name)}<br>{'<br>'.join(lines)}</div>
<img class="where" src="where_{stem}.png" alt="where {view.id} looks in its frame"></div>"""


def _plots(out: Path, result, gamma: float | None) -> tuple[str, str]:
    """Writes scores.png and timeline.png into `out`; returns (their HTML, the legend saying what the scores
    mean)."""
    label = "match probability" if result.relevance_on == "probability" else "relevance score"
    score_distribution_plot(out / "scores.png", result.relevance, result.selection.indices, label, gamma)
    timeline_plot(out / "timeline.png", result.views, result.relevance, result.selection.indices, label, gamma)
    plots = """<h2>Relevance of every candidate</h2><img class="plot" src="scores.png" alt="score distribution">
<img class="plot" src="timeline.png" alt="scores over the episode">"""
    model = result.config["model"]
    raw = RAW_SCORES.get(model["description"].get("kind")) if model else None
    used = "match probability" if result.relevance_on == "probability" else "raw score"
    legend = (f'<p class="legend"><b>score</b>: the model\'s raw score, {html.escape(raw or "on its own scale")}.'
              + (f" <b>probability</b>: {html.escape(PROBABILITY)}." if result.probability is not None else "")
              + f" The selector uses the {used}.</p>")
    return plots, legend


_STYLE = """body { font-family: system-ui, sans-serif; margin: 24px; background: #fafafa; color: #222; }
h1 { font-size: 1.4em; } table { border-collapse: collapse; margin-bottom: 16px; }
th { text-align: left; padding: 2px 12px 2px 0; color: #555; font-weight: 600; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(min(100%, 320px), 1fr)); gap: 16px; }
.card { background: white; border: 1px solid #ddd; border-radius: 6px; padding: 8px; position: relative; }
.rank { position: absolute; top: 12px; left: 12px; background: #e67e22; color: white; border-radius: 50%;
        width: 28px; height: 28px; text-align: center; line-height: 28px; font-weight: bold; }
.view, .where { width: 100%; height: auto; display: block; } .where { margin-top: 6px; }
.meta { font-size: 0.9em; margin-top: 4px; } .plot { max-width: 100%; display: block; margin: 8px 0; }
.seconds, .legend { color: #777; font-size: 0.85em; }"""


def _page(result, rows: dict, legend: str, cards: Sequence[str], plots: str) -> str:
    """report.html: the summary table (`rows`), the cards in selection order, the plots and the timings."""
    table = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in rows.items())
    seconds = " &middot; ".join(f"{k} {v:.3f} s" for k, v in result.seconds.items())
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>omnieqa: {html.escape(result.question)}</title>
<style>
{_STYLE}
</style></head><body>
<h1>{html.escape(result.question)}</h1>
<table>{table}</table>
<h2>Selected views, in selection order</h2>
{legend}
<div class="cards">{''.join(cards)}</div>
{plots}
<p class="seconds">{seconds}</p>
</body></html>
"""
