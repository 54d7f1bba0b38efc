"""OpenEQA's pickled habitat-sim agent states, read without habitat_sim, and pose files."""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from omnieqa.render.errors import RenderError
from omnieqa.render.poses import read_pose_folder, read_pose_txt, read_state, state_camera_to_world

SCENE_ID = "/datasets01/hm3d/090121/val/00862-LT9Jq6dN3Ea/LT9Jq6dN3Ea.basis.glb"


def _stub_modules(state_form: str):
    """Stand-ins for habitat_sim.agent.agent (attrs slotted classes) and numpy-quaternion, registered under the
    real module names so that pickle writes exactly the globals a real state file holds. numpy-quaternion's
    quaternion pickles as REDUCE of `quaternion.quaternion` with (w, x, y, z) (checked with pickletools on
    numpy-quaternion 2024.0); attrs >= 22.2 pickles slotted classes' state as a dict, older attrs as a tuple."""

    class quaternion:  # noqa: N801 - the real class name
        def __init__(self, w, x, y, z):
            self.w, self.x, self.y, self.z = w, x, y, z

        def __reduce__(self):
            return quaternion, (self.w, self.x, self.y, self.z)

    def attrs_class(name, fields):
        def getstate(self):
            values = {f: getattr(self, f) for f in fields}
            return values if state_form == "dict" else tuple(values.values())

        def init(self, **kw):
            for f in fields:
                setattr(self, f, kw[f])

        cls = type(name, (), {"__slots__": fields, "__getstate__": getstate, "__init__": init,
                              "__module__": "habitat_sim.agent.agent"})
        return cls

    agent_fields = ("position", "rotation", "sensor_states") if state_form != "tuple7" else (
        "position", "rotation", "velocity", "angular_velocity", "force", "torque", "sensor_states")
    mod = types.ModuleType("habitat_sim.agent.agent")
    mod.AgentState = attrs_class("AgentState", agent_fields)
    mod.SixDOFPose = attrs_class("SixDOFPose", ("position", "rotation"))
    quat_mod = types.ModuleType("quaternion")
    quaternion.__module__, quaternion.__qualname__ = "quaternion", "quaternion"
    quat_mod.quaternion = quaternion
    return {"habitat_sim": types.ModuleType("habitat_sim"), "habitat_sim.agent": types.ModuleType("habitat_sim.agent"),
            "habitat_sim.agent.agent": mod, "quaternion": quat_mod}


def write_states(folder: Path, agents: list[tuple[np.ndarray, tuple, float]], state_form: str = "dict",
                 protocol: int = 4, scene_id: str = SCENE_ID) -> list[Path]:
    """Pickle OpenEQA-style states: {"scene_id", "agent_state", "resolution", "hfov"} per (position, quaternion
    (w, x, y, z), rgb sensor height) into NNNNN.pkl, then take the stub modules away again."""
    modules = _stub_modules(state_form)
    saved = {k: sys.modules.get(k) for k in modules}
    sys.modules.update(modules)
    try:
        mod, quat = modules["habitat_sim.agent.agent"], modules["quaternion"].quaternion
        folder.mkdir(parents=True, exist_ok=True)
        paths = []
        for i, (position, q, height) in enumerate(agents):
            position = np.asarray(position, np.float32)  # Magnum vectors become float32 arrays
            rgb = mod.SixDOFPose(position=position + np.float32([0, height, 0]), rotation=quat(*q))
            extra = {k: np.zeros(3) for k in ("velocity", "angular_velocity", "force", "torque")}
            agent = mod.AgentState(position=position, rotation=quat(*q), sensor_states={"rgb": rgb, "depth": rgb},
                                   **(extra if state_form == "tuple7" else {}))
            path = folder / f"{i:05d}.pkl"
            path.write_bytes(pickle.dumps({"scene_id": scene_id, "agent_state": agent, "resolution": (1080, 1920),
                                           "hfov": 90}, protocol=protocol))
            paths.append(path)
        return paths
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def axis_angle_quaternion(axis, angle: float) -> tuple:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return (np.cos(angle / 2), *(np.sin(angle / 2) * axis))


@pytest.mark.parametrize("state_form,protocol", [("dict", 4), ("dict", 2), ("tuple3", 4), ("tuple7", 5)])
def test_state_pose_is_the_rgb_sensor_transform(tmp_path, state_form, protocol):
    axis, angle = np.array([0.2, 1.0, -0.3]), 2.1
    position = np.array([1.5, 0.1, -2.25])
    write_states(tmp_path, [(position, axis_angle_quaternion(axis, angle), 1.2)], state_form, protocol)
    assert "habitat_sim.agent.agent" not in sys.modules and "quaternion" not in sys.modules
    state = read_state(tmp_path / "00000.pkl")
    assert state.scene_id == SCENE_ID
    pose = state_camera_to_world(state, state.sensor_height)
    # reference computed another way: Rodrigues' formula, and the sensor offset (0, h, 0) in the agent's frame
    rotation, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)
    np.testing.assert_allclose(pose[:3, :3], rotation, atol=1e-6)
    np.testing.assert_allclose(pose[:3, 3], position + rotation @ [0.0, 1.2, 0.0], atol=1e-5)
    np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])


def test_folder_uses_the_first_state_sensor_height_as_extract_frames_does(tmp_path):
    yaw = axis_angle_quaternion([0, 1, 0], np.pi / 3)
    write_states(tmp_path, [([0, 0, 0], (1, 0, 0, 0), 1.0), ([1, 0, 2], yaw, 1.4)])
    poses = read_pose_folder(tmp_path)
    assert [n for n, _ in poses] == [0, 1]
    # the simulator is configured from 00000.pkl, so frame 1's camera is 1.0 m above its agent, not 1.4 m
    np.testing.assert_allclose(poses[1][1][:3, 3], [1, 1.0, 2], atol=1e-6)
    np.testing.assert_allclose(poses[1][1][:3, :3] @ [0, 0, -1], [-np.sin(np.pi / 3), 0, -np.cos(np.pi / 3)],
                               atol=1e-6)  # turning left (+yaw about y) from looking down -z


class _Exploit:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("payload", ["os.system", "builtins.eval"])
def test_a_pickle_with_any_other_global_is_refused_without_running(tmp_path, payload):
    marker = tmp_path / "ran"
    bad = tmp_path / "00000.pkl"
    if payload == "os.system":
        bad.write_bytes(pickle.dumps({"scene_id": "x", "agent_state": _Exploit(marker)}))
    else:
        bad.write_bytes(b"cbuiltins\neval\n(V__import__('os').system('touch " + str(marker).encode() + b"')\ntR.")
    with pytest.raises(RenderError) as info:
        read_state(bad)
    assert not marker.exists()
    message = str(info.value)
    assert str(bad) in message and payload.replace("builtins.", "builtins.") in message.replace("posix.", "os.")
    assert "\n" not in message


def test_bad_states_give_one_line_errors(tmp_path):
    (tmp_path / "00000.pkl").write_bytes(b"\x80\x04not a pickle")
    with pytest.raises(RenderError, match="not a readable OpenEQA state pickle"):
        read_state(tmp_path / "00000.pkl")
    write_states(tmp_path / "q", [([0, 0, 0], (2, 0, 0, 0), 1.0)])
    with pytest.raises(RenderError, match="norm 2"):
        read_state(tmp_path / "q" / "00000.pkl")


def test_pose_text_files_are_checked_for_rigidity(tmp_path):
    rotation, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.9]))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, [1, 2, 3]
    good = tmp_path / "00000.txt"
    np.savetxt(good, pose, fmt="%.6f")  # as extract-frames.py writes it
    np.testing.assert_allclose(read_pose_txt(good), pose, atol=1e-6)
    for name, matrix, problem in [("scaled", pose @ np.diag([2, 2, 2, 1]), "not a rigid"),
                                  ("mirrored", pose @ np.diag([1, 1, -1, 1]), "not a rigid"),
                                  ("projective", np.vstack([pose[:3], [0, 0, 1, 1]]), "last row")]:
        path = tmp_path / f"{name}.txt"
        np.savetxt(path, matrix, fmt="%.6f")
        with pytest.raises(RenderError, match=problem):
            read_pose_txt(path)
    (tmp_path / "short.txt").write_text("1 0 0")
    with pytest.raises(RenderError, match="holds 3 numbers"):
        read_pose_txt(tmp_path / "short.txt")
