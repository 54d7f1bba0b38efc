"""Method configuration: candidates + relevance model + selector, and the named presets built from JSON files.

The presets in `omnieqa/presets/*.json` are the paper's method and baselines (DESIGN.md's table). Any field can be
overridden, e.g. `load_preset("ours").override(model="lite", k=3, gamma=0.02)`, and `load_method` reads the
method specs every command's `--method` takes: a preset name, or a variant such as "ours:tau=0.9,uniform=index".
Every threshold and weight is checked here, where a configuration is built, so the CLI, the presets, the variants
and the service all refuse an out-of-range value with one line naming the setting and its range.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo

from ..errors import OmniEQAError, read_json_file
from ..presets import preset_names


class PresetError(OmniEQAError, ValueError):
    """An unknown preset name or an invalid config file."""


class SelectorConfig(BaseModel):
    """Which selector and its parameters. `threshold_on`: what gamma (DAGS) and the relevance of MMR and Top-K
    use. Every model's probability has BLIP-2's meaning (lite's and CLIP's are calibrated to it), so one gamma,
    tau and lam serve every model; "probability" falls back to the raw score only for a model with none (a CLIP
    checkpoint with no fitted calibration), where gamma then applies to that model's cosine. `uniform`: see
    `omnieqa.selection`.

    Ranges: gamma is a probability in [0, 1] when `threshold_on` is "probability" (for a model with no probability
    it then thresholds the cosine, whose range holds [0, 1]); with "score" it is any finite number, as raw scores
    have each model's own scale (BLIP-2's logit difference is unbounded). tau is a cosine similarity, in [-1, 1].
    lam weighs relevance against similarity, in [0, 1]."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: Literal["dags", "top_k", "mmr", "uniform"]
    gamma: float = Field(0.1, description="DAGS's relevance threshold (see the ranges above)")
    tau: float = Field(0.97, ge=-1.0, le=1.0, description="DAGS's similarity threshold, a cosine")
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

    @model_validator(mode="after")
    def _gamma_range(self) -> "SelectorConfig":
        # a probability threshold above 1 (or below 0) passes no view (or all): DAGS would quietly run its
        # uniform fallback (or ignore relevance), so it is refused rather than run
        if self.threshold_on == "probability" and not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma {self.gamma:g}: must be in [0, 1], a match probability (threshold_on=score "
                             "thresholds the raw score, on the model's own scale)")
        if not math.isfinite(self.gamma):
            raise ValueError(f"gamma {self.gamma:g}: must be a finite number (with threshold_on=score, on the "
                             "model's raw score)")
        return self


class RefineConfig(BaseModel):
    """Question-conditioned refinement of the selected views (`omnieqa.refine`): each view's direction and field
    of view are searched around where it looks, coarse to fine. Each view's fov is first set into `fov_range`;
    then at every step size s of `steps` the view is turned by -s, 0 or +s in yaw and pitch or its fov changed by
    +-s (kept in `fov_range`); the best move by match probability is taken when it gains more than `min_gain`.
    Views that then look at the same place (`merge_deg`) are merged and the freed slots refilled from the next
    candidates. Then each view is widened to `frame_fov`. No move or merge loses a chosen view's central
    `keep_deg` cone."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    steps: tuple[float, ...] = Field((45.0, 15.0), min_length=1, description="step sizes in degrees, coarse "
                                     "to fine (the first reaches a face's seams, the second makes a 15-degree "
                                     "lattice within 60 degrees of the start; turns that would lose the kept "
                                     "region, keep_deg, are never probed)")
    fov_range: tuple[float, float] = Field((60.0, 60.0), description="smallest and largest fov the search looks "
                                           "through, degrees; a view is first set into it (by default every view "
                                           "is searched at 60 degrees, where lite's probability finds the "
                                           "evidence best, and then framed)")
    min_gain: float = Field(0.0, ge=0.0, allow_inf_nan=False, description="a move must raise the match "
                            "probability by more than this")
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
        if not all(s > 0 and math.isfinite(s) for s in steps):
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
    candidates: str = Field("cube", description="cube, ring:N, views:NAME,..., local:<layout .json file> "
                            "(`omnieqa.layouts`), or frames")
    face_size: int | None = Field(None, ge=1, description="cube face px; None: a quarter of the frame width")
    interpolation: Literal["nearest", "bilinear", "bicubic"] = Field("bilinear", description="how faces sample "
                                                                     "the panorama (part of the memory key)")
    model: str | None = Field(None, description="relevance model spec; None for selectors that need none")
    fine_tuned: bool = Field(False, description="the paper runs it with the fine-tuned BLIP-2 adapter")
    selector: SelectorConfig
    k: int = Field(5, ge=1)
    refine: RefineConfig | None = Field(None, description="refine the selected views (None: as selected)")
    shortlist: int | None = Field(None, ge=1, description="BLIP-2's two-stage relevance: ITC ranks every view and "
                                  "ITM scores the N best only, the others get probability 0 (None: ITM on every "
                                  "view, the paper's)")

    @field_validator("candidates")
    @classmethod
    def _candidates(cls, candidates: str) -> str:
        from ..layouts import check_candidates  # numpy and the projection: not on the command line's start-up

        return check_candidates(candidates)

    @model_validator(mode="after")
    def _shortlist_needs_blip2(self) -> "MethodConfig":
        # only BLIP-2 has a cheap first stage (ITC) before an expensive one (ITM); the other models score in one
        if self.shortlist is not None and self.model is not None and self.model.split(":")[0] != "blip2":
            raise ValueError(f"shortlist {self.shortlist}: only a blip2 model ranks by ITC before ITM, not "
                             f"{self.model}")
        return self

    def override(self, **changes) -> "MethodConfig":
        """A copy with top-level fields (name, model, k, ...) or selector fields (gamma, tau, lam, threshold_on,
        similarity, uniform) replaced; None values are ignored; refine=True/False turns the default refinement on or off.
        An unknown setting or a value out of its range raises PresetError naming it (and the range)."""
        name = changes.get("name") or self.name
        unknown = [key for key in changes if key not in SETTINGS]
        if unknown:
            raise PresetError(f"method {name!r}: unknown setting {unknown[0]!r}; the settings are "
                              f"{', '.join(SETTINGS)}")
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
            raise PresetError(f"method {name!r}: {_first_error(exc, MethodConfig)}") from None


# what `override` and a variant ("ours:tau=0.9") may set: the method's fields and its selector's
SETTINGS = tuple(dict.fromkeys([*(f for f in MethodConfig.model_fields if f != "description"),
                                *(f for f in SelectorConfig.model_fields if f != "name")]))


def _field(model: type[BaseModel], loc: tuple) -> FieldInfo | None:
    """The field a validation error's `loc` points at, through nested configs (selector, refine)."""
    info = None
    for part in loc:
        if model is None or part not in model.model_fields:
            return None
        info = model.model_fields[part]
        kinds = (info.annotation, *get_args(info.annotation))
        model = next((t for t in kinds if isinstance(t, type) and issubclass(t, BaseModel)), None)
    return info


def _allowed(info: FieldInfo) -> str:
    """The range a field's bounds allow: "[0, 1]", "(0, 180)", ">= 1"."""
    bounds = {name: getattr(m, name) for m in info.metadata for name in ("ge", "gt", "le", "lt") if hasattr(m, name)}
    low = next((f"{'[' if n == 'ge' else '('}{bounds[n]:g}" for n in ("ge", "gt") if n in bounds), None)
    high = next((f"{bounds[n]:g}{']' if n == 'le' else ')'}" for n in ("le", "lt") if n in bounds), None)
    if low and high:
        return f"in {low}, {high}"
    if low:
        return f"{'>=' if low[0] == '[' else '>'} {low[1:]}"
    return f"{'<=' if high[-1] == ']' else '<'} {high[:-1]}" if high else "finite"


def _first_error(exc: ValidationError, model: type[BaseModel] | None = None) -> str:
    """One line for a model's first validation error: a value out of its field's range (in `model`, the validated
    class) names the field, the value and the range ("gamma 2: must be in [0, 1]"); a validator's own message is
    kept as it is."""
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "the file's top level"
    if err["type"] == "value_error":
        return str(err["ctx"]["error"])
    info = None if model is None else _field(model, err["loc"])
    if info is not None and err["type"] in ("greater_than_equal", "greater_than", "less_than_equal", "less_than",
                                            "finite_number"):
        return f"{err['loc'][-1]} {err['input']!r}: must be {_allowed(info)}"
    return f"{where}: {err['msg']}"


def _read_method(path, what: str) -> MethodConfig:
    """The MethodConfig of a JSON file in the presets' schema; PresetError naming the file and the wrong field.
    what: the file's role in the message ("preset file", "config file")."""
    from pathlib import Path

    data = read_json_file(path, f"the {what}")
    try:
        return MethodConfig.model_validate(data)
    except ValidationError as exc:
        raise PresetError(f"{what} {Path(path)}: {_first_error(exc, MethodConfig)}") from None


def load_preset(name: str) -> MethodConfig:
    """The named preset (see `preset_names()`)."""
    path = resources.files("omnieqa.presets").joinpath(f"{name}.json")
    if not path.is_file():
        raise PresetError(f"unknown method {name!r}; the presets are {', '.join(preset_names())}")
    return _read_method(path, "preset file")


def load_config_file(path) -> MethodConfig:
    """A user's own preset (`--config FILE`): a JSON file in the schema of `omnieqa/presets/*.json`, the method
    named by its "name". A file that cannot be read, is not JSON or has a wrong field is one PresetError (or
    FileError) naming the file and the field."""
    return _read_method(path, "config file")


def load_method(spec: str) -> MethodConfig:
    """The method a `--method` spec names, for every command that takes one: a preset ("ours") or a variant of
    one, "ours:tau=0.9,gamma=0.05" (name=value pairs of `SETTINGS`; a value is read as JSON when it parses, else
    as text: "uniform=index", "refine=true"). The config is named as written, so variants stay apart in results."""
    base, _, params = spec.partition(":")
    config = load_preset(base.strip())
    changes: dict = {}
    for item in filter(None, params.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise PresetError(f"method {spec!r}: expected name=value after ':', got {item!r}")
        try:
            changes[key.strip()] = json.loads(value)
        except ValueError:
            changes[key.strip()] = value.strip()
    return config.override(name=spec, **changes)
