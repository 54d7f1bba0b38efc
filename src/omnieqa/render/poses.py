"""Camera poses to render at: OpenEQA's `NNNNN.txt` matrices and its pickled habitat-sim agent states.

Poses are 4x4 camera-to-world matrices in habitat's world (y up; the camera looks down its -z, +x right, +y up).

OpenEQA's `NNNNN.pkl` files hold `{"scene_id": str, "agent_state": habitat_sim.agent.agent.AgentState, ...}`;
an AgentState (an attrs slotted class) holds `position` (float32 array), `rotation` (a numpy-quaternion
`quaternion.quaternion`, which pickles as a call of the class with (w, x, y, z)) and `sensor_states`
({"rgb": SixDOFPose, ...}). `StateUnpickler` maps exactly those globals (and NumPy's array reconstructors) onto
local types, so no habitat_sim or numpy-quaternion is needed, and refuses every other global before it is
called: a state file cannot run code.

OpenEQA's `extract-frames.py` builds one simulator per episode whose rgb sensor sits `h` above the agent, with
`h = sensor_states["rgb"].position.y - position.y` of the episode's FIRST state file, and then sets each agent
state (habitat infers the sensors from the agent, so the stored sensor rotations are not used). The saved pose is
the sensor node's absolute transform: translate(position) * rotate(rotation) * translate(0, h, 0).
"""

from __future__ import annotations

import io
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import RenderError

POSE_FILE = re.compile(r"^(\d+)\.(txt|pkl)$")
_RIGID_TOLERANCE = 1e-3  # the 6 decimals of OpenEQA's pose files leave errors near 1e-6
_UNIT_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Quaternion:
    """numpy-quaternion's `quaternion.quaternion(w, x, y, z)`, as far as state files need it."""

    w: float
    x: float
    y: float
    z: float

    def matrix(self) -> np.ndarray:
        """(3, 3) rotation of this unit quaternion (Hamilton convention, as Magnum and numpy-quaternion use)."""
        w, x, y, z = self.w, self.x, self.y, self.z
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class _AttrsRecord:
    """An attrs slotted class's pickled form: attrs >= 22.2 stores {field: value}, older releases a tuple in
    field order. Unpickling only sets attributes; nothing is validated or called here."""

    fields: tuple[str, ...] = ()
    _tuple_layouts: dict[int, tuple[str, ...]] = {}

    def __setstate__(self, state):
        if isinstance(state, dict):
            values = state
        elif isinstance(state, tuple) and len(state) in self._tuple_layouts:
            values = dict(zip(self._tuple_layouts[len(state)], state))
        else:
            raise pickle.UnpicklingError(f"unexpected {type(self).__name__} state of type {type(state).__name__}")
        self.__dict__.update(values)


class SixDOFPose(_AttrsRecord):
    """habitat_sim.agent.agent.SixDOFPose: position, rotation."""

    _tuple_layouts = {2: ("position", "rotation")}


class AgentState(_AttrsRecord):
    """habitat_sim.agent.agent.AgentState: position, rotation, sensor_states (habitat-sim <= 0.2 also kept
    velocity, angular_velocity, force and torque between rotation and sensor_states)."""

    _tuple_layouts = {3: ("position", "rotation", "sensor_states"),
                      7: ("position", "rotation", "velocity", "angular_velocity", "force", "torque", "sensor_states")}


def _numpy_globals() -> dict[tuple[str, str], object]:
    try:  # numpy >= 2 (numpy.core is a deprecated alias there)
        from numpy._core import multiarray, numeric
    except ImportError:
        from numpy.core import multiarray, numeric
    allowed: dict[tuple[str, str], object] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for core in ("numpy.core", "numpy._core"):  # pickles written by numpy 1.x name numpy.core, 2.x numpy._core
        allowed[(f"{core}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{core}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{core}.numeric", "_frombuffer")] = numeric._frombuffer  # protocol 5
    return allowed


def _latin1_bytes(text: str, encoding: str) -> bytes:
    """Protocol 2 stores bytes (a NumPy array's data) as `_codecs.encode(text, "latin1")`; only that is allowed."""
    if encoding != "latin1" or not isinstance(text, str):
        raise pickle.UnpicklingError(f"_codecs.encode with {encoding!r} is not how a state file stores bytes")
    return text.encode("latin1")


_ALLOWED: dict[tuple[str, str], object] = {
    ("_codecs", "encode"): _latin1_bytes,
    ("habitat_sim.agent.agent", "AgentState"): AgentState,
    ("habitat_sim.agent.agent", "SixDOFPose"): SixDOFPose,
    ("quaternion", "quaternion"): Quaternion,
}


_NUMPY = _numpy_globals()


class StateUnpickler(pickle.Unpickler):
    """Unpickles OpenEQA state files; any global outside the allowed set is refused before it is looked up."""

    def __init__(self, file, path: Path):
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str):
        allowed = _ALLOWED.get((module, name)) or _NUMPY.get((module, name))
        if allowed is None:
            raise RenderError(self.path, f"refusing to unpickle {module}.{name}: an OpenEQA state file holds only "
                                         "habitat_sim AgentState/SixDOFPose, quaternion and NumPy arrays")
        return allowed


@dataclass(frozen=True)
class State:
    """One OpenEQA state file: scene path as stored, agent position (3,), rotation and rgb sensor position (3,)."""

    path: Path
    scene_id: str
    position: np.ndarray
    rotation: Quaternion
    rgb_position: np.ndarray

    @property
    def sensor_height(self) -> float:
        """Height of the rgb sensor above the agent (m), as extract-frames.py configures its simulator."""
        return float(self.rgb_position[1] - self.position[1])


def _vector(path: Path, value, what: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64) if isinstance(value, (np.ndarray, list, tuple)) else None
    if array is None or array.shape != (3,) or not np.all(np.isfinite(array)):
        raise RenderError(path, f"{what} is not three finite numbers")
    return array


def _quaternion(path: Path, value) -> Quaternion:
    if isinstance(value, (list, tuple, np.ndarray)) and np.asarray(value).shape == (4,):
        x, y, z, w = (float(v) for v in value)  # habitat's quat_from_coeffs order: [x, y, z, w]
        value = Quaternion(w, x, y, z)
    if not isinstance(value, Quaternion):
        raise RenderError(path, f"agent rotation is a {type(value).__name__}, not a quaternion")
    norm = float(np.sqrt(value.w ** 2 + value.x ** 2 + value.y ** 2 + value.z ** 2))
    if not np.isfinite(norm) or abs(norm - 1.0) > _UNIT_TOLERANCE:
        raise RenderError(path, f"agent rotation quaternion has norm {norm:.6g}; habitat requires a unit quaternion")
    return value


def read_state(path: str | Path) -> State:
    """One OpenEQA `NNNNN.pkl` state file, read without habitat_sim and without running any code it holds."""
    path = Path(path)
    try:
        data = StateUnpickler(io.BytesIO(path.read_bytes()), path).load()
    except RenderError:
        raise
    except FileNotFoundError:
        raise RenderError(path, "state file not found") from None
    except Exception as exc:  # a truncated or foreign pickle raises anything from EOFError to TypeError
        raise RenderError(path, f"is not a readable OpenEQA state pickle ({type(exc).__name__}: {exc})") from None
    agent = data.get("agent_state") if isinstance(data, dict) else None
    if not isinstance(agent, AgentState) or not isinstance(data.get("scene_id"), str):
        raise RenderError(path, "is not an OpenEQA state file (expected a dict with scene_id and agent_state)")
    sensors = getattr(agent, "sensor_states", None)
    rgb = sensors.get("rgb") if isinstance(sensors, dict) else None
    if not isinstance(rgb, SixDOFPose):
        raise RenderError(path, "agent_state has no rgb sensor state")
    return State(path=path, scene_id=data["scene_id"], position=_vector(path, getattr(agent, "position", None),
                                                                         "agent position"),
                 rotation=_quaternion(path, getattr(agent, "rotation", None)),
                 rgb_position=_vector(path, getattr(rgb, "position", None), "rgb sensor position"))


def state_camera_to_world(state: State, sensor_height: float) -> np.ndarray:
    """(4, 4) camera-to-world of the rgb sensor, as extract-frames.py saves it (see the module docstring)."""
    rotation = state.rotation.matrix()
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = state.position + rotation @ np.array([0.0, sensor_height, 0.0])
    return pose


def check_rigid(path: Path, matrix: np.ndarray) -> np.ndarray:
    """The matrix if it is a rigid camera-to-world transform (rotation and translation), else a RenderError."""
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_TOLERANCE):
        raise RenderError(path, f"last row is {np.round(matrix[3], 6).tolist()}, not [0, 0, 0, 1]")
    rotation = matrix[:3, :3]
    deviation = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if deviation > _RIGID_TOLERANCE or np.linalg.det(rotation) < 0:
        raise RenderError(path, f"is not a rigid camera-to-world pose (R^T R differs from I by {deviation:.3g}, "
                                f"det R = {np.linalg.det(rotation):.3g}); scaled, sheared or mirrored poses are refused")
    return matrix


def read_pose_txt(path: str | Path) -> np.ndarray:
    """(4, 4) float64 camera-to-world matrix of a pose file (16 numbers, as `np.savetxt` writes it)."""
    path = Path(path)
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise RenderError(path, "pose file holds something other than numbers; expected a 4x4 matrix") from None
    if values.size != 16 or not np.all(np.isfinite(values)):
        raise RenderError(path, f"pose file holds {values.size} numbers{'' if values.size != 16 else ' (some not finite)'}; "
                                "expected 16 finite numbers (a 4x4 matrix)")
    return check_rigid(path, values.reshape(4, 4))


def read_pose_folder(folder: str | Path) -> list[tuple[int, np.ndarray]]:
    """(frame number, (4, 4) camera-to-world) for every `NNNNN.txt` or `NNNNN.pkl` in a folder, in number order.

    A number with both files takes the `.txt` (what habitat itself wrote); `.pkl` states share the sensor height
    of the folder's first state file, as extract-frames.py does. Every pose is read and checked before returning.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RenderError(folder, "pose folder not found")
    found: dict[int, dict[str, Path]] = {}
    for p in folder.iterdir():
        if m := POSE_FILE.match(p.name):
            found.setdefault(int(m.group(1)), {})[m.group(2)] = p
    if not found:
        raise RenderError(folder, "no poses found (expected NNNNN.txt 4x4 matrices or OpenEQA NNNNN.pkl states)")
    states = {n: read_state(files["pkl"]) for n, files in found.items() if "txt" not in files}
    height = read_state(found[min(n for n, f in found.items() if "pkl" in f)]["pkl"]).sensor_height if states else 0.0
    poses = []
    for number in sorted(found):
        files = found[number]
        pose = read_pose_txt(files["txt"]) if "txt" in files else state_camera_to_world(states[number], height)
        poses.append((number, pose))
    return poses
