"""Method configuration: candidates + relevance model + selector, and the named presets built from JSON files.

The presets in `omnieqa/presets/*.json` are the paper's method and baselines (DESIGN.md's table). Any field can be
overridden, e.g. `load_preset("ours").override(model="lite", k=3, gamma=0.02)`.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import OmniEQAError
from .layouts import check_candidates
from .presets import preset_names


class PresetError(OmniEQAError, ValueError):
    """An unknown preset name or an invalid config file."""


class SelectorConfig(BaseModel):
    """Which selector and its parameters. `threshold_on`: what gamma (DAGS) and the relevance of MMR and Top-K
    use. Every model's probability has BLIP-2's meaning (lite's and CLIP's are calibrated to it), so one gamma,
    tau and lam serve every model; "probability" falls back to the raw score only for a model with none (a CLIP
    checkpoint with no fitted calibration), where gamma must be set on that model's score scale. `uniform`: see `omnieqa.selection`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: Literal["dags", "top_k", "mmr", "uniform"]
    gamma: float = 0.1
    tau: float = 0.97
    lam: float = Field(0.5, ge=0.0, le=1.0)
    threshold_on: Literal["probability", "score"] = "probability"
    similarity: Literal["redundancy", "cosine"] = Field(
        "redundancy", description="what MMR's penalty weighs: 'redundancy', the model's calibrated probability that "
        "a candidate shows what a chosen view shows (lite and CLIP with a fitted map; other models have none and "
        "use the cosine), or 'cosine', the embeddings' cosine (the paper's MMR). DAGS's tau always tests the cosine")
    uniform: Literal["temporal", "index"] = Field(
        "temporal", description="uniform sampling (the uniform selector, DAGS's fallback) and ties in relevance: "
        "'temporal' spreads K moments in time, a horizontal face from each; 'index' spreads over the candidate "
        "indices (floor and ceiling faces included) and breaks ties by index")


class RefineConfig(BaseModel):
    """Question-conditioned refinement of the selected views (`omnieqa.refine`): each view's direction and field
    of view are searched around where it looks, coarse to fine. Each view's fov is first set into `fov_range`;
    then at every step size s of `steps` the view is turned by -s, 0 or +s in yaw and pitch or its fov changed by
    +-s (kept in `fov_range`); the best move by match probability is taken when it gains more than `min_gain`.
    Views that then look at the same place (`merge_deg`) are merged and the freed slots refilled from the next
    candidates. Then each view is widened to `frame_fov`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    steps: tuple[float, ...] = Field((45.0, 15.0), min_length=1, description="step sizes in degrees, coarse "
                                     "to fine (the first reaches a face's seams, the second makes a 15-degree "
                                     "lattice within 60 degrees of the start; turns that would lose the kept "
                                     "region, keep_deg, are never probed)")
    fov_range: tuple[float, float] = Field((60.0, 60.0), description="smallest and largest fov the search looks "
                                           "through, degrees; a view is first set into it (by default every view "
                                           "is searched at 60 degrees, where lite's probability finds the "
                                           "evidence best, and then framed)")
    min_gain: float = Field(0.0, ge=0.0, description="a move must raise the match probability by more than this")
    frame_fov: float | None = Field(120.0, description="after the search, widen each view to this fov, degrees "
                                    "(None: keep the searched fov)")
    merge_deg: float | None = Field(40.0, gt=0.0, lt=180.0, description="after the search, two views of one frame "
                                    "whose axes are at most this many degrees apart are one view (the more probable, "
                                    "in the earlier slot) and the freed slot goes to the next candidate by relevance, "
                                    "searched the same way (None: never merge)")
    keep_deg: float | None = Field(25.0, ge=0.0, lt=90.0, description="every selected view's central cone of this "
                                   "radius, degrees (at most its half fov), stays in sight of a refined view: a move "
                                   "or merge that would lose it is never taken, so refinement never loses what the "
                                   "selector chose there (None: moves are free)")

    @field_validator("steps")
    @classmethod
    def _positive(cls, steps):
        if any(s <= 0 for s in steps):
            raise ValueError(f"refinement steps must be positive degrees, got {list(steps)}")
        return steps

    @field_validator("frame_fov")
    @classmethod
    def _frame_fov(cls, fov):
        if fov is not None and not 1.0 <= fov <= 179.0:
            raise ValueError(f"frame_fov must be in [1, 179] degrees or null, got {fov}")
        return fov

    @model_validator(mode="after")
    def _keep_fits(self):
        narrowest = self.frame_fov if self.frame_fov is not None else self.fov_range[0]
        if self.keep_deg is not None and 2.0 * self.keep_deg > narrowest:
            raise ValueError(f"keep_deg {self.keep_deg} must be at most half the narrowest view refinement ends "
                             f"with ({narrowest} degrees: frame_fov, or fov_range's low end without framing)")
        return self

    @field_validator("fov_range")
    @classmethod
    def _fov_range(cls, fov):
        if not 1.0 <= fov[0] <= fov[1] <= 179.0:
            raise ValueError(f"fov_range must be two degrees with 1 <= low <= high <= 179, got {list(fov)}")
        return fov


class MethodConfig(BaseModel):
    """One method: how candidates are made, which relevance model scores them, which selector picks K, and
    whether the chosen views are then refined."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    description: str = ""
    candidates: str = Field("cube", description="cube, ring:N, views:NAME,..., a layout .json file "
                            "(`omnieqa.layouts`), or frames")
    face_size: int | None = Field(None, ge=1, description="cube face px; None: a quarter of the frame width")
    interpolation: Literal["nearest", "bilinear", "bicubic"] = Field("bilinear", description="how faces sample "
                                                                     "the panorama (part of the memory key)")
    model: str | None = Field(None, description="relevance model spec; None for selectors that need none")
    fine_tuned: bool = Field(False, description="the paper runs it with the fine-tuned BLIP-2 adapter")
    selector: SelectorConfig
    k: int = Field(5, ge=1)
    refine: RefineConfig | None = Field(None, description="refine the selected views (None: as selected)")

    @field_validator("candidates")
    @classmethod
    def _candidates(cls, candidates: str) -> str:
        return check_candidates(candidates)

    def override(self, **changes) -> "MethodConfig":
        """A copy with top-level fields (name, model, k, ...) or selector fields (gamma, tau, lam, threshold_on,
        similarity, uniform) replaced; None values are ignored; refine=True/False turns the default refinement on or off."""
        refine = changes.pop("refine", None)
        changes = {key: value for key, value in changes.items() if value is not None}
        selector_fields = set(SelectorConfig.model_fields) - {"name"}
        selector = {key: changes.pop(key) for key in list(changes) if key in selector_fields}
        if "selector" in changes and isinstance(changes["selector"], str):
            selector["name"] = changes.pop("selector")
        data = self.model_dump()
        data["selector"].update(selector)
        data.update(changes)
        if isinstance(refine, bool):  # --refine / --no-refine: the default search, or none
            data["refine"] = RefineConfig().model_dump() if refine else None
        elif refine is not None:
            data["refine"] = refine
        try:
            return MethodConfig.model_validate(data)
        except ValidationError as exc:
            raise PresetError(f"invalid override of method {self.name!r}: {_first_error(exc)}") from None


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    return f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}"


def load_preset(name: str) -> MethodConfig:
    """The named preset (see `preset_names()`)."""
    path = resources.files("omnieqa.presets").joinpath(f"{name}.json")
    if not path.is_file():
        raise PresetError(f"unknown method {name!r}; the presets are {', '.join(preset_names())}")
    try:
        return MethodConfig.model_validate(json.loads(path.read_text()))
    except (ValueError, ValidationError) as exc:
        detail = _first_error(exc) if isinstance(exc, ValidationError) else str(exc)
        raise PresetError(f"preset file {path}: {detail}") from None
