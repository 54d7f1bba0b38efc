"""Candidate layouts: which pinhole views of every equirectangular frame are the candidates.

A layout is a list of views (yaw, pitch, fov in degrees; DESIGN.md's axes: yaw turns right, pitch looks up, fov
is the horizontal field of view of a square view) applied to every frame. Spelled as:

- `cube`: the paper's six faces (front, right, back, left at pitch 0; top, bottom), fov 90;
- `ring:N`: N horizontal views at equal yaw steps from yaw 0, fov 90, then top and bottom;
- `views:NAME,NAME,...`: views named by their angles, e.g. `views:y0p0f90,y45p0f60` (`view_name`);
- `local:<file>`, a JSON file: `{"views": [{"yaw_deg": 0, "pitch_deg": 0, "fov_deg": 90}, ...]}` (or just the list);
- `frames`: no layout, the whole (perspective) frames are the candidates.

A view's name depends only on its geometry: a cube face keeps its name ("front" ...), any other view is named by
its angles rounded to 0.1 degree ("y45p-10f75"). So view ids ("000123/front", "000123/y45p-10f75") are the same
in every layout and can be parsed back into angles without the layout, which is what lets refined views
(`omnieqa.refine`) and views of any layout share the memory's naming.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from . import registry
from .errors import FileError, ParameterError, read_json_file
from .projection import FACE_ANGLES, FACES

FOV_RANGE = (1.0, 179.0)  # a pinhole view's horizontal field of view must stay inside (0, 180)
_NAMED = re.compile(r"^y(-?\d+(?:\.\d)?)p(-?\d+(?:\.\d)?)f(\d+(?:\.\d)?)$")


def _round(x: float) -> float:
    x = round(float(x), 1)
    return 0.0 if x == 0 else x  # no "-0"


def _wrap_yaw(yaw: float) -> float:
    """yaw in (-180, 180]."""
    yaw = _round(yaw) % 360.0
    return _round(yaw - 360.0 if yaw > 180.0 else yaw)


@dataclass(frozen=True, order=True)
class ViewSpec:
    """One pinhole view of a frame: yaw in (-180, 180], pitch in [-90, 90], fov in [1, 179] degrees, all
    rounded to 0.1 degree (so that the name, which is the view's identity, determines them exactly)."""

    yaw_deg: float
    pitch_deg: float
    fov_deg: float = 90.0

    def __post_init__(self):
        pitch, fov = _round(self.pitch_deg), _round(self.fov_deg)
        if not -90.0 <= pitch <= 90.0:
            raise ParameterError(f"view pitch {self.pitch_deg} degrees: must be in [-90, 90]")
        if not FOV_RANGE[0] <= fov <= FOV_RANGE[1]:
            raise ParameterError(f"view fov {self.fov_deg} degrees: must be in [{FOV_RANGE[0]:g}, "
                                 f"{FOV_RANGE[1]:g}]")
        object.__setattr__(self, "yaw_deg", _wrap_yaw(self.yaw_deg))
        object.__setattr__(self, "pitch_deg", pitch)
        object.__setattr__(self, "fov_deg", fov)

    @property
    def angles(self) -> tuple[float, float, float]:
        return self.yaw_deg, self.pitch_deg, self.fov_deg

    @property
    def name(self) -> str:
        return view_name(*self.angles)

    @property
    def horizontal(self) -> bool:
        """Whether the view looks sideways rather than at the ceiling or floor (|pitch| < 45 degrees)."""
        return abs(self.pitch_deg) < 45.0


_FACE_OF = {(*FACE_ANGLES[f], 90.0): f for f in FACES}


@lru_cache(maxsize=16384)  # refinement names every view it probes, and probes the same views again and again
def view_name(yaw_deg: float, pitch_deg: float, fov_deg: float) -> str:
    """The name of a view: its cube face's when it is one, else "y<yaw>p<pitch>f<fov>" (0.1 degree)."""
    key = (_wrap_yaw(yaw_deg), _round(pitch_deg), _round(fov_deg))
    return _FACE_OF.get(key) or f"y{key[0]:g}p{key[1]:g}f{key[2]:g}"


@lru_cache(maxsize=4096)
def parse_view_name(name: str) -> ViewSpec:
    """Inverse of `view_name`; ParameterError for anything else."""
    if name in FACES:
        return ViewSpec(*FACE_ANGLES[name], 90.0)
    match = _NAMED.match(name)
    if not match:
        raise ParameterError(f"not a view name: {name!r} (a cube face, {', '.join(FACES)}, or "
                             "y<yaw>p<pitch>f<fov> in degrees, e.g. y45p-10f75)")
    spec = ViewSpec(*(float(g) for g in match.groups()))
    if spec.name != name:
        raise ParameterError(f"view name {name!r} is not canonical: the same view is {spec.name!r}")
    return spec


@dataclass(frozen=True)
class Layout:
    """The candidate views of every frame, in view order; `spec` is the canonical spelling (part of the memory key:
    equal layouts, equal spec, wherever their file lies)."""

    spec: str
    views: tuple[ViewSpec, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.views)


CUBE = Layout("cube", tuple(ViewSpec(*FACE_ANGLES[f], 90.0) for f in FACES))


class _ViewEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    yaw_deg: float
    pitch_deg: float = 0.0
    fov_deg: float = 90.0


class _LayoutFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = ""
    views: list[_ViewEntry] = Field(min_length=1)


def ring(n: int) -> Layout:
    """`ring:n`: n horizontal 90-degree views at yaw 0, 360/n, ... and the top and bottom faces."""
    if n < 1:
        raise ParameterError(f"layout ring:{n}: needs at least 1 horizontal view")
    return _layout(f"ring:{n}", [ViewSpec(360.0 * i / n, 0.0, 90.0) for i in range(n)]
                   + [CUBE.views[4], CUBE.views[5]])


def _layout(spec: str, views: list[ViewSpec]) -> Layout:
    """The layout of these views, spelled `spec` unless they are the cube's (one memory for equal layouts)."""
    names = [v.name for v in views]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ParameterError(f"layout {spec}: the view {repeated[0]} appears more than once")
    return CUBE if tuple(names) == CUBE.names else Layout(spec, tuple(views))


def _from_names(names: list[str]) -> Layout:
    views = [parse_view_name(n) for n in names]
    canonical = "views:" + ",".join(v.name for v in views)
    return _layout(canonical, views)


def _from_file(path: Path) -> Layout:
    data = read_json_file(path, "the layout file")
    try:
        parsed = _LayoutFile.model_validate({"views": data} if isinstance(data, list) else data)
        views = [ViewSpec(v.yaw_deg, v.pitch_deg, v.fov_deg) for v in parsed.views]
        return _from_names([v.name for v in views])
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        raise FileError(path, f"not a layout: {where}: {err['msg']} (expected {{\"views\": [{{\"yaw_deg\": ..., "
                              "\"pitch_deg\": ..., \"fov_deg\": ...}, ...]}})") from None
    except ParameterError as exc:
        raise FileError(path, str(exc)) from None


def parse_layout(spec: str) -> Layout:
    """The layout `spec` names (see the module docstring), built through the registry; `frames` has none and is
    refused here, and so is a bare path (a layout file is written local:<file>)."""
    spec = str(spec).strip()
    if spec.partition(":")[0] not in registry.names("layout"):
        if spec.startswith(("/", ".", "~")) or spec.endswith(".json") or Path(spec).is_file():
            raise ParameterError(f"candidates {spec!r} is a path: write local:{spec} for a layout file")
        raise ParameterError(f"candidates {spec!r}: expected frames or a registered layout: "
                             f"{', '.join(registry.names('layout'))}")
    config = registry.parse("layout", spec)
    return registry.get("layout", config.name).build(config)


@dataclass(frozen=True)
class CubeLayout:
    """`cube`: the paper's six faces."""

    name: str = "cube"

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "CubeLayout":
        if rest:
            raise ParameterError(f"layout {name}:{rest}: {name} takes no parameters")
        return cls(name)

    def __str__(self) -> str:
        return self.name


@dataclass(frozen=True)
class RingLayout:
    """`ring:N`: N horizontal views and the top and bottom faces (`ring`)."""

    name: str
    count: int

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "RingLayout":
        if not rest.isdigit():
            raise ParameterError(f"layout {name}:{rest}: {name}:N needs a whole number N of horizontal views")
        return cls(name, int(rest))

    def __str__(self) -> str:
        return f"{self.name}:{self.count}"


@dataclass(frozen=True)
class NamedLayout:
    """`views:NAME,NAME,...`: views named by their angles (`view_name`)."""

    name: str
    views: tuple[str, ...]

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "NamedLayout":
        return cls(name, tuple(n.strip() for n in rest.split(",") if n.strip()) or ("",))

    def __str__(self) -> str:
        return f"{self.name}:" + ",".join(self.views)


@dataclass(frozen=True)
class FileLayout:
    """`local:<file>`: a layout JSON file on this machine (see the module docstring)."""

    name: str
    path: str

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "FileLayout":
        if not rest:
            raise ParameterError(f"layout {name}: names no file; write {name}:<layout .json file>")
        path = os.path.expanduser(rest)
        if not Path(path).is_file():
            raise FileError(path, "no such layout file")
        return cls(name, path)

    def __str__(self) -> str:
        return f"{self.name}:{self.path}"


def _cube(config: CubeLayout) -> Layout:
    return CUBE


# ring and views layouts are built once: memories and engines ask for the layout per frame
@lru_cache(maxsize=64)
def _ring(config: RingLayout) -> Layout:
    return ring(config.count)


@lru_cache(maxsize=64)
def _views(config: NamedLayout) -> Layout:
    return _from_names(list(config.views))


def _file(config: FileLayout) -> Layout:
    return _from_file(Path(config.path))


def check_candidates(spec: str) -> str:
    """The canonical spelling of a candidates setting (`frames` or a layout's spec); errors as `parse_layout`."""
    return "frames" if str(spec).strip() == "frames" else parse_layout(spec).spec


registry.builtin("layout", "cube", CubeLayout, _cube, "nothing", "the paper's six cube faces, fov 90")
registry.builtin("layout", "ring", RingLayout, _ring, "nothing",
                  "ring:N: N horizontal 90-degree views at equal yaw steps, then the top and bottom faces")
registry.builtin("layout", "views", NamedLayout, _views, "nothing",
                  "views:NAME,...: views named by their angles, e.g. views:y0p0f90,y45p0f60")
registry.builtin("layout", "local", FileLayout, _file, "a layout JSON file",
                  "local:<file>: the views a JSON file lists, {\"views\": [{\"yaw_deg\", \"pitch_deg\", "
                  "\"fov_deg\"}, ...]}")
