"""The seam-room episode: real object crops placed across cube-face seams at exactly known directions.

Each frame is its own box room (`synthetic.room_meshes`, every surface in one PALETTE colour that names the room)
holding a few flat textured quads that face the camera. A quad's texture is a pinhole crop cut at generation time
from the sample panoramas in `examples/sample_episode` (provenance in its SOURCES.md): a bed, a sofa, a bathtub,
... Seen from the camera a quad is exactly the cone of a pinhole view centred on it, so its four corner directions
say where it is: a view sees the whole object iff it sees the four corners (`projection.coverage`). Objects are
centred so that they straddle a cube seam (a vertical one at yaw +-45 / +-135, or the edge of the top or the
bottom face) and share at least MIN_FACE_SHARE of their area with every face they touch, some within one view of
ring:8 and some not, and no two overlap (MARGIN_DEG apart at least).

All rooms go into one GLB (stored z-up as HM3D), 12 m apart; `render.openeqa.render_scene` (what `omnieqa render
scene` runs) renders it at the frames' poses, so `omnieqa render scene OUT/scene/seam_rooms.glb --poses
OUT/scene/poses --out COPY --width W` renders the same frames again. `questions.json` beside the frames lists
every object with its question, frame, corners and evidence faces; `load_seam_questions` reads it back.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import FileError, ParameterError
from ..projection import contains_whole, equirect_to_perspective, face_fractions, visible_fraction
from ..projection.geometry import camera_rotation
from ..store import atomic_write
from .episode_writer import pose_text
from .openeqa import render_scene
from .rasterizer import FrameSpec
from .synthetic import HALF, HEIGHT, PALETTE_NAMES, _grid, _pil, _textured, room_meshes, save_glb

#: where the crops are cut from: the repository's sample episode (five real panoramas)
SAMPLES = Path(__file__).resolve().parents[3] / "examples" / "sample_episode"
FORMAT = 1  # bump when the placement or the file's meaning changes
ROOM_SPACING = 12.0  # m between room centres along x (rooms are 2 * HALF wide)
CAMERA_HEIGHT = HEIGHT / 2
DISTANCE = 1.0  # m from the camera to an object's centre (less where a very wide object would leave the room)
MAX_WIDTH_DEG = 170.0
WIDTH_RANGE = (40.0, 70.0)  # angular widths drawn for placed objects
MIN_FACE_SHARE = 0.1
MARGIN_DEG = 4.0
TEXTURE_WIDTH = 256


@dataclass(frozen=True)
class Crop:
    """A pinhole crop of a sample panorama: `source` file, the view (degrees) and height / width of the image."""

    source: str
    yaw_deg: float
    pitch_deg: float
    fov_deg: float
    aspect: float

    def cut(self, samples: Path = SAMPLES, width: int = TEXTURE_WIDTH) -> np.ndarray:
        """(round(width * aspect), width, 3) uint8 crop."""
        from ..images import read_image

        path = Path(samples) / self.source
        if not path.is_file():
            raise FileError(path, "sample panorama not found; the seam room cuts its object crops from "
                                  "examples/sample_episode of the omnieqa repository (pass samples=its folder)")
        size = (max(1, round(width * self.aspect)), width)
        return equirect_to_perspective(read_image(path), self.yaw_deg, self.pitch_deg, self.fov_deg, size)

    def height_deg(self, width_deg: float) -> float:
        """The angular height of this crop shown width_deg wide on a quad facing the camera."""
        return 2 * math.degrees(math.atan(self.aspect * math.tan(math.radians(width_deg) / 2)))


#: object kind -> crops of it, chosen by looking and kept where the offline `lite` model scores a view centred on
#: the rendered object above the straddling faces (`benchmarks/seam_lite.py`; its beds are the weakest)
CROPS: dict[str, tuple[Crop, ...]] = {
    "bed": (Crop("01_bedroom.jpg", 41.7, -47.3, 90.0, 0.8), Crop("01_bedroom.jpg", -49.8, -47.3, 90.0, 0.8),
            Crop("02_bedroom_suite.jpg", -74.4, -17.4, 30.0, 0.8)),
    "sofa": (Crop("02_bedroom_suite.jpg", 54.0, -33.2, 50.0, 0.7), Crop("00_living_room.jpg", 154.2, -31.5, 60.0, 0.6)),
    "bathtub": (Crop("04_bathroom.jpg", 101.4, -24.4, 50.0, 0.6),),
    "washbasin": (Crop("04_bathroom.jpg", 51.5, -33.2, 55.0, 0.8),),
    "TV": (Crop("03_hotel_room.jpg", -49.4, -9.3, 45.0, 0.8), Crop("03_hotel_room.jpg", -49.4, -9.3, 30.0, 0.7)),
    "refrigerator": (Crop("00_living_room.jpg", 25.8, -9.7, 32.0, 1.3),),
    "chest of drawers": (Crop("01_bedroom.jpg", 85.6, -20.9, 30.0, 1.0),),
    "dining table": (Crop("00_living_room.jpg", -42.7, -36.7, 60.0, 0.75),),
}
KINDS: tuple[str, ...] = tuple(CROPS)
#: the seams an object is placed across: (kind, yaw) of a vertical seam, or of the side face whose top / bottom edge
SEAMS: tuple[tuple[str, float], ...] = (*[("vertical", y) for y in (45.0, 135.0, -135.0, -45.0)],
                                         *[(k, y) for k in ("top", "bottom") for y in (0.0, 90.0, 180.0, -90.0)])


def question_text(name: str, room: str) -> str:
    return f"Where is the {name} in the {room} room?"


@dataclass(frozen=True, eq=False)
class SeamQuestion:
    """One placed object and the question about it.

    corners: (4, 3) unit directions of its corners in the frame's camera axes (x right, y up, z forward), top
    left, top right, bottom right, bottom left; yaw/pitch (degrees) of its centre; width/height: its angular
    extent (degrees) between opposite edges through the centre; faces: the share of its area on each cube face it
    overlaps (summing to 1).
    """

    question: str
    name: str
    room: str
    frame: int
    yaw_deg: float
    pitch_deg: float
    width_deg: float
    height_deg: float
    corners: np.ndarray
    faces: dict[str, float]
    crop: Crop
    distance: float = DISTANCE

    @property
    def evidence(self) -> tuple[str, ...]:
        """View ids ("000003/front") of the cube faces the object overlaps, largest share first."""
        return tuple(f"{self.frame:06d}/{f}" for f in sorted(self.faces, key=lambda f: -self.faces[f]))

    def cone(self, margin_deg: float = 0.0) -> tuple[float, float, float, float]:
        """The object as a view (yaw, pitch, fov, aspect) for `projection.in_view`: the directions it covers, grown
        (or shrunk, margin_deg < 0) by margin_deg on every side."""
        w, h = self.width_deg / 2 + margin_deg, self.height_deg / 2 + margin_deg
        if not (0.0 < w < 90.0 and 0.0 < h < 90.0):
            raise ParameterError(f"margin_deg {margin_deg}: the {self.name}'s cone would be {2 * w:g} x {2 * h:g} "
                                 "degrees; it must stay between 0 and 180")
        return self.yaw_deg, self.pitch_deg, 2 * w, math.tan(math.radians(h)) / math.tan(math.radians(w))

    def contained_by(self, yaw_deg: float, pitch_deg: float, fov_deg: float, aspect: float = 1.0) -> bool:
        """Whether a view of this frame sees the whole object."""
        return contains_whole(self.corners, yaw_deg, pitch_deg, fov_deg, aspect)

    def seen_whole_by(self, views: Iterable[Sequence[float]]) -> bool:
        """Whether any of views, each (frame, yaw_deg, pitch_deg, fov_deg[, aspect]), is of this object's frame and
        sees the whole object: the whole-object metric of a selection."""
        return any(int(v[0]) == self.frame and self.contained_by(*v[1:]) for v in views)

    def seen_fraction(self, yaw_deg: float, pitch_deg: float, fov_deg: float, aspect: float = 1.0) -> float:
        """The share of the object's area a view of this frame sees."""
        return visible_fraction(self.corners, yaw_deg, pitch_deg, fov_deg, aspect)

    def to_json(self) -> dict:
        return {"question": self.question, "name": self.name, "room": self.room, "frame": self.frame,
                "evidence": list(self.evidence), "yaw_deg": self.yaw_deg, "pitch_deg": self.pitch_deg,
                "width_deg": self.width_deg, "height_deg": self.height_deg,
                "corners": [[float(v) for v in c] for c in self.corners], "faces": self.faces,
                "distance_m": self.distance, "crop": vars(self.crop)}

    @classmethod
    def from_json(cls, record: dict) -> "SeamQuestion":
        return cls(question=record["question"], name=record["name"], room=record["room"], frame=int(record["frame"]),
                   yaw_deg=float(record["yaw_deg"]), pitch_deg=float(record["pitch_deg"]),
                   width_deg=float(record["width_deg"]), height_deg=float(record["height_deg"]),
                   corners=np.asarray(record["corners"], np.float64), faces=dict(record["faces"]),
                   crop=Crop(**record["crop"]), distance=float(record["distance_m"]))


def _quad_offsets(yaw_deg: float, pitch_deg: float, width_deg: float, height_deg: float) -> np.ndarray:
    # corners at unit distance along the axis: forward +- tan(w/2) right +- tan(h/2) up (TL, TR, BR, BL)
    right, up, forward = camera_rotation(yaw_deg, pitch_deg).T
    a, b = math.tan(math.radians(width_deg) / 2), math.tan(math.radians(height_deg) / 2)
    return np.stack([forward - a * right + b * up, forward + a * right + b * up, forward + a * right - b * up,
                     forward - a * right - b * up])


def place(name: str, crop: Crop, frame: int, yaw_deg: float, pitch_deg: float, width_deg: float,
          room: str) -> SeamQuestion:
    """An object of angular width width_deg (height from the crop's aspect) centred at (yaw, pitch) of a frame."""
    if not 0.0 < width_deg <= MAX_WIDTH_DEG:
        raise ParameterError(f"width_deg {width_deg}: an object is a flat quad facing the camera, between 0 and "
                             f"{MAX_WIDTH_DEG:g} degrees wide")
    height_deg = crop.height_deg(width_deg)
    if height_deg > MAX_WIDTH_DEG:
        raise ParameterError(f"width_deg {width_deg}: the {name} crop (height / width {crop.aspect}) would be "
                             f"{height_deg:.0f} degrees high, more than {MAX_WIDTH_DEG:g}")
    offsets = _quad_offsets(yaw_deg, pitch_deg, width_deg, height_deg)
    corners = offsets / np.linalg.norm(offsets, axis=1, keepdims=True)  # equal norms: still one plane
    # the farthest the centre may be while every corner stays 5 cm inside the room, whatever the camera's heading
    limit = float((min(HALF, CAMERA_HEIGHT) - 0.05) / np.linalg.norm(offsets, axis=1).max())
    return SeamQuestion(question=question_text(name, room), name=name, room=room, frame=frame,
                        yaw_deg=float(yaw_deg), pitch_deg=float(pitch_deg), width_deg=float(width_deg),
                        height_deg=height_deg, corners=corners, faces=face_fractions(corners), crop=crop,
                        distance=min(DISTANCE, limit))


def overlaps(a: SeamQuestion, b: SeamQuestion, margin_deg: float = MARGIN_DEG) -> bool:
    """Whether two objects of one frame come within margin_deg of each other (in view)."""
    return visible_fraction(a.corners, *b.cone(margin_deg)) > 0.0


def _candidate(rng: np.random.Generator, seam: tuple[str, float], name: str, crop: Crop, frame: int,
               room: str) -> SeamQuestion:
    width = float(rng.uniform(*WIDTH_RANGE))
    height = crop.height_deg(width)
    kind, yaw = seam
    if kind == "vertical":  # centre within (half width - 10 degrees) of the seam: across it, often off ring:8's yaws
        return place(name, crop, frame, yaw + rng.uniform(-1, 1) * (width / 2 - 10), rng.uniform(-20, 20), width,
                     room)
    pitch = (45.0 if kind == "top" else -45.0) + rng.uniform(-1, 1) * max(height / 2 - 10, 0.0)
    return place(name, crop, frame, yaw + rng.uniform(-30, 30), pitch, width, room)


def place_frame(rng: np.random.Generator, frame: int, names: Sequence[str], instance: dict[str, int],
                room: str, tries: int = 200) -> list[SeamQuestion]:
    """One object of each name in a frame, each across its own seam, none overlapping another; `instance` counts
    the objects of each name placed so far (it picks their crops in turn)."""
    placed: list[SeamQuestion] = []
    seams = [SEAMS[i] for i in rng.permutation(len(SEAMS))]
    for name in names:
        crop = CROPS[name][instance.get(name, 0) % len(CROPS[name])]
        for _ in range(tries):
            seam = seams[int(rng.integers(len(seams)))]
            q = _candidate(rng, seam, name, crop, frame, room)
            if len(q.faces) >= 2 and min(q.faces.values()) >= MIN_FACE_SHARE and \
                    not any(overlaps(q, p) or overlaps(p, q) for p in placed):
                placed.append(q)
                seams.remove(seam)
                instance[name] = instance.get(name, 0) + 1
                break
        else:
            raise ParameterError(f"could not place a {name} in frame {frame} beside {len(placed)} other objects "
                                 f"in {tries} tries; ask for fewer objects per frame")
    return placed


def frame_pose(frame: int, heading_deg: float) -> np.ndarray:
    """(4, 4) camera-to-world (habitat's axes, the camera looking down -z) of a frame: its room's centre, upright,
    rotated heading_deg about +y."""
    pose = np.eye(4)
    pose[:3, :3] = camera_rotation(heading_deg, 0.0)  # a rotation about +y, in habitat's axes as in ours
    pose[:3, 3] = [frame * ROOM_SPACING, CAMERA_HEIGHT, 0.0]
    return pose


_FLIP_Z = np.diag([1.0, 1.0, -1.0])  # project camera axes (z forward) <-> habitat's (looks down -z)


def write_rooms(path: str | Path, frames: Sequence[Sequence[SeamQuestion]], poses: Sequence[np.ndarray],
                samples: Path = SAMPLES) -> Path:
    """One GLB (stored z-up) holding room k, coloured PALETTE[k], around poses[k] with the objects of frames[k]."""
    import trimesh

    meshes, crops = [], {}
    for k, (objects, pose) in enumerate(zip(frames, poses)):
        meshes += room_meshes(trimesh, offset=(k * ROOM_SPACING, 0.0, 0.0), colour=k)
        to_world = pose[:3, :3] @ _FLIP_Z
        for q in objects:
            if q.crop not in crops:
                crops[q.crop] = _pil(q.crop.cut(samples), "PNG")
            offsets = _quad_offsets(q.yaw_deg, q.pitch_deg, q.width_deg, q.height_deg) * q.distance
            tl, tr, _, bl = offsets @ to_world.T + pose[:3, 3]
            meshes.append(_textured(trimesh, *_grid(bl, tr - tl, tl - bl, 1), crops[q.crop]))
    return save_glb(trimesh, meshes, path, "z")


def _settings(n_frames: int, seed: int, width: int, objects_per_frame: int) -> dict:
    return {"format": FORMAT, "n_frames": n_frames, "seed": seed, "width": width,
            "objects_per_frame": objects_per_frame}


def seam_layout(n_frames: int = 6, seed: int = 0, objects_per_frame: int = 4) -> tuple[list[list[SeamQuestion]],
                                                                                      list[np.ndarray]]:
    """The objects of each frame and each frame's (4, 4) pose, as `seam_episode` renders them (nothing written)."""
    if not 1 <= n_frames <= len(PALETTE_NAMES):
        raise ParameterError(f"n_frames {n_frames}: each frame is a room named by its colour, so 1 to "
                             f"{len(PALETTE_NAMES)} frames")
    if not 1 <= objects_per_frame <= 5:
        raise ParameterError(f"objects_per_frame {objects_per_frame}: 1 to 5 objects fit across a frame's seams")
    rng = np.random.default_rng(seed)
    instance: dict[str, int] = {}
    frames, poses = [], []
    for k in range(n_frames):
        names = [KINDS[(k * objects_per_frame + i) % len(KINDS)] for i in range(objects_per_frame)]
        frames.append(place_frame(rng, k, names, instance, PALETTE_NAMES[k]))
        poses.append(frame_pose(k, float(rng.uniform(-180, 180))))
    return frames, poses


def seam_episode(out_folder: str | Path, n_frames: int = 6, seed: int = 0, width: int = 1024,
                 objects_per_frame: int = 4, samples: str | Path = SAMPLES, gpu: bool = False,
                 show_progress: bool = False) -> list[SeamQuestion]:
    """Render the seam-room episode into out_folder (OpenEQA layout: NNNNN-rgb.png, NNNNN.txt, width x width / 2
    equirectangular frames) with `questions.json` beside the frames and the scene and poses under scene/.

    Frame k is the room named PALETTE_NAMES[k] ("Where is the bed in the blue room?"), so n_frames is at most 8;
    each frame holds objects_per_frame objects of distinct kinds, the kinds taken in turn over the episode.
    Deterministic in (n_frames, seed, width, objects_per_frame); a re-run renders only missing frames.
    """
    spec = FrameSpec(width=width)
    frames, poses = seam_layout(n_frames, seed, objects_per_frame)
    out = Path(out_folder)
    settings = _settings(n_frames, seed, width, objects_per_frame)
    questions_file = out / "questions.json"
    if questions_file.exists():
        try:
            previous = json.loads(questions_file.read_text()).get("settings")
        except ValueError:
            previous = None
        if previous != settings:
            raise FileError(questions_file, f"holds a seam episode made with {previous}, not {settings}; "
                                            "write the new one into another folder")
    scene = write_rooms(out / "scene" / "seam_rooms.glb", frames, poses, Path(samples))
    (out / "scene" / "poses").mkdir(parents=True, exist_ok=True)
    for k, pose in enumerate(poses):
        atomic_write(out / "scene" / "poses" / f"{k:05d}.txt", pose_text(pose).encode())
    render_scene(scene, out / "scene" / "poses", out, spec, up="z", gpu=gpu, show_progress=show_progress)
    questions = [q for objects in frames for q in objects]
    document = {"about": "Seam-room episode (omnieqa.render.seams): each frame is one room holding real object "
                         "crops cut from examples/sample_episode (see its SOURCES.md) across cube-face seams; "
                         "corners are unit directions in the frame's camera axes (x right, y up, z forward), "
                         "evidence the cube faces each object overlaps.",
                "settings": settings, "scene": "scene/seam_rooms.glb",
                "questions": [q.to_json() for q in questions]}
    atomic_write(questions_file, json.dumps(document, indent=1).encode())
    return questions


def load_seam_questions(folder: str | Path) -> list[SeamQuestion]:
    """The questions `seam_episode` wrote into folder/questions.json."""
    path = Path(folder) / "questions.json"
    if not path.is_file():
        raise FileError(path, "not found; write a seam episode with omnieqa.render.seams.seam_episode first")
    try:
        return [SeamQuestion.from_json(r) for r in json.loads(path.read_text())["questions"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise FileError(path, f"is not a seam episode's questions file ({type(exc).__name__}: {exc})") from None
