"""`omnieqa render` on inputs it must refuse or notice (issue 24): scenes the loader cannot read, folders rendered
with other settings, changed poses, killed writers' temporary files, a wrong --up; the resampling map's fast build;
every render command's help naming only its own options."""

from __future__ import annotations

import importlib.util
import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer.main
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.projection.maps import cube_to_equirect_map
from omnieqa.render.synthetic import box_room
from test_render_cli import WALK, one_line_error, write_poses, yaw_pose
from test_render_poses import write_states

runner = CliRunner()
COLOUR = (200, 30, 60)  # the box's texture, one colour


def box_scene():
    """A unit box (centred on the origin) with a one-colour PNG texture, as a trimesh scene."""
    import trimesh
    from PIL import Image

    box = trimesh.creation.box()
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    texture = Image.fromarray(np.full((8, 8, 3), COLOUR, np.uint8))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.PBRMaterial(
        baseColorTexture=texture))
    return trimesh.Scene(box)


def write_gltf(folder: Path, edit=None, image: str | None = None, uri: str | None = None) -> Path:
    """The box as folder/box.gltf with its buffers beside it; `image`: move the texture into that file, referenced
    by `uri` (default: its name); `edit(document)` changes the JSON before it is written."""
    folder.mkdir(parents=True, exist_ok=True)
    files = box_scene().export(file_type="gltf")  # model.gltf and its buffers (the texture embedded in one)
    document = json.loads(files.pop("model.gltf"))
    for name, data in files.items():
        (folder / name).write_bytes(data)
    if image is not None:
        png = cv2.imencode(".png", np.full((8, 8, 3), COLOUR[::-1], np.uint8))[1].tobytes()
        (folder / image).write_bytes(png)
        document["images"] = [{"uri": uri or image, "mimeType": "image/png"}]
    if edit is not None:
        edit(document)
    path = folder / "box.gltf"
    path.write_text(json.dumps(document))
    return path


def write_glb(path: Path, edit) -> Path:
    """The box as a GLB whose JSON chunk `edit(document)` has changed (chunk re-padded, lengths rewritten)."""
    data = box_scene().export(file_type="glb")
    length = struct.unpack("<I", data[12:16])[0]
    document = json.loads(data[20:20 + length])
    edit(document)
    chunk = json.dumps(document).encode()
    chunk += b" " * (-len(chunk) % 4)
    body = struct.pack("<II", len(chunk), 0x4E4F534A) + chunk + data[20 + length:]
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    return path


def render(scene: Path, poses: Path, out: Path, *extra: str):
    return runner.invoke(app, ["render", "scene", str(scene), "--poses", str(poses), "--out", str(out), *extra])


def add_required(*names):
    def edit(document):
        document["extensionsUsed"] = sorted({*document.get("extensionsUsed", []), *names})
        document["extensionsRequired"] = sorted({*document.get("extensionsRequired", []), *names})
    return edit


def draco_primitive(document):
    # only the primitive says it: no extensionsUsed, as some exporters write it
    document["meshes"][0]["primitives"][0]["extensions"] = {
        "KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}}


DRACO = ("has Draco-compressed meshes (KHR_draco_mesh_compression), which the renderer does not decode; export the "
         "scene without Draco compression")


@pytest.mark.parametrize("case", ["draco listed", "draco in a primitive", "draco gltf", "ktx required",
                                  "two required", "basisu required", "missing image", "escaped image",
                                  "missing buffer", "not json"])
def test_scenes_the_loader_cannot_read_are_refused_in_one_line_before_anything_is_written(tmp_path, case):
    poses = write_poses(tmp_path / "poses", [np.eye(4)])
    folder = tmp_path / "scene"
    if case == "draco listed":
        scene, problem = write_glb(tmp_path / "box.glb", add_required("KHR_draco_mesh_compression")), DRACO
    elif case == "draco in a primitive":
        scene, problem = write_glb(tmp_path / "box.glb", draco_primitive), DRACO
    elif case == "draco gltf":
        scene, problem = write_gltf(folder, draco_primitive), DRACO
    elif case == "ktx required":
        scene = write_gltf(folder, add_required("KHR_texture_ktx"))
        problem = "requires the glTF extension KHR_texture_ktx, which the renderer does not support"
    elif case == "two required":
        scene = write_glb(tmp_path / "box.glb", add_required("KHR_texture_transform", "KHR_mesh_quantization"))
        problem = ("requires the glTF extensions KHR_mesh_quantization, KHR_texture_transform, which the renderer "
                   "does not support")
    elif case == "basisu required":
        scene = write_glb(tmp_path / "box.glb", add_required("KHR_texture_basisu"))
        problem = ("has Basis-compressed textures (KHR_texture_basisu), which only habitat-sim reads; download the "
                   "hm3d-val-glb-v0.2 set (plain GLB with JPEG/PNG textures) and point at its .glb files")
    elif case == "missing image":
        scene = write_gltf(folder, image="box texture.png")
        (folder / "box texture.png").unlink()
        scene, problem = folder / "box texture.png", "not found (image 0 of box.gltf)"
    elif case == "escaped image":  # a %-escaped URI, which trimesh reads as written (a white frame)
        write_gltf(folder, image="box texture.png", uri="box%20texture.png")
        scene = folder / "box%20texture.png"
        problem = "not found (image 0 of box.gltf); box texture.png is there, but the loader decodes no %-escapes"
    elif case == "missing buffer":
        write_gltf(folder)
        (folder / "gltf_buffer_1.bin").unlink()
        scene, problem = folder / "gltf_buffer_1.bin", "not found (buffer 1 of box.gltf)"
    else:
        scene = folder / "box.gltf"
        folder.mkdir()
        scene.write_text("{ not json")
        problem = "is not a glTF JSON file (Expecting property name enclosed in double quotes: line 1 column 3 " \
                  "(char 2))"
    out = tmp_path / "out"
    result = render(folder / "box.gltf" if "image" in case or "buffer" in case else scene, poses, out, "--width", "64")
    assert one_line_error(result) == f"error: {scene}: {problem}"
    assert not out.exists() or not list(out.iterdir())


def test_a_gltf_with_external_buffers_and_image_renders_its_texture(tmp_path):
    """The control for the refusals above: the same files, all present, render the texture's colour all round
    (the camera sits inside the box) and no warning."""
    scene = write_gltf(tmp_path / "scene", image="box_texture.png")
    out = tmp_path / "out"
    result = render(scene, write_poses(tmp_path / "poses", [np.eye(4)]), out, "--width", "64", "--up", "y")
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"1 frames rendered, 0 already there: {out}"
    frame = cv2.imread(str(out / "00000-rgb.png"))[..., ::-1]
    assert np.abs(frame.astype(int) - COLOUR).max() <= 2


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    root = tmp_path_factory.mktemp("rooms")
    return box_room(root / "room.glb"), box_room(root / "other.glb", texture_size=32)


def test_a_folder_rendered_with_other_settings_is_refused_naming_the_difference(rooms, tmp_path):
    room, other = rooms
    poses, out = write_poses(tmp_path / "poses", WALK), tmp_path / "out"
    assert render(room, poses, out, "--width", "64").exit_code == 0
    frames = {p.name: p.read_bytes() for p in out.glob("*-rgb.png")}
    record = out / "render.json"
    tail = "; pass --overwrite to render them again, or choose another --out"
    for extra, difference in [(["--width", "128"], "--width 64, not --width 128"),
                              (["--width", "64", "--up", "y"], "--up z, not --up y"),
                              (["--perspective", "64x32"], "--width 64, not --perspective 64x32 --hfov 90.0")]:
        result = render(room, poses, out, *extra)
        assert one_line_error(result) == f"error: {record}: the frames here were rendered with {difference}{tail}"
    result = render(other, poses, out, "--width", "64")
    assert re.fullmatch(rf"error: {re.escape(str(record))}: the frames here were rendered with another scene "
                        rf"\(content hash [0-9a-f]{{12}}\.\.\., this one [0-9a-f]{{12}}\.\.\.\){re.escape(tail)}",
                        one_line_error(result))
    assert {p.name: p.read_bytes() for p in out.glob("*-rgb.png")} == frames
    result = render(room, poses, out, "--width", "128", "--overwrite")
    assert result.output.strip() == f"4 frames rendered, 0 already there: {out}"
    assert {cv2.imread(str(p)).shape for p in out.glob("*-rgb.png")} == {(64, 128, 3)}
    assert render(room, poses, out, "--width", "128").output.strip() == f"0 frames rendered, 4 already there: {out}"
    record.unlink()  # frames of an omnieqa that recorded nothing: their settings are unknown
    result = render(room, poses, out, "--width", "128")
    assert one_line_error(result) == (f"error: {out}: holds frames but no render.json saying how they were rendered; "
                                      "pass --overwrite to render them again")


def test_render_openeqa_checks_every_episodes_settings_before_rendering(tmp_path):
    scenes = tmp_path / "scenes"
    box_room(scenes / "00800-TestRoom" / "TestRoom.glb")
    states, out = tmp_path / "states", tmp_path / "frames"
    episodes = ["hm3d-v0/900-hm3d-TestRoom", "hm3d-v0/901-hm3d-TestRoom"]
    for episode in episodes:
        write_states(states / episode, [([0, 0.2, 0], (1, 0, 0, 0), 1.3), ([1, 0.2, 0], (1, 0, 0, 0), 1.3)],
                     scene_id="/datasets01/hm3d/090121/val/00800-TestRoom/TestRoom.basis.glb")
    args = ["render", "openeqa", "--states-root", str(states), "--scenes-root", str(scenes), "--out", str(out),
            *[a for e in episodes for a in ("--episode", e)]]
    assert runner.invoke(app, [*args, "--width", "64"]).exit_code == 0
    for episode in episodes:  # a frame still to render in each; the second episode's settings differ
        (out / episode / "00001-rgb.png").unlink()
    (out / episodes[1] / "render.json").write_text(json.dumps(
        {**json.loads((out / episodes[1] / "render.json").read_text()), "up": "y"}))
    result = runner.invoke(app, [*args, "--width", "64"])
    assert one_line_error(result) == (f"error: {out / episodes[1] / 'render.json'}: the frames here were rendered "
                                      "with --up y, not --up z; pass --overwrite to render them again, or choose "
                                      "another --out")
    assert not any((out / e / "00001-rgb.png").exists() for e in episodes)  # the first one's neither
    result = runner.invoke(app, [*args, "--width", "64", "--overwrite"])
    assert result.output.strip() == f"2 episodes: 4 frames rendered, 0 already there, 0 episodes missing: {out}"
    assert json.loads((out / episodes[1] / "render.json").read_text())["up"] == "z"


def test_a_changed_pose_file_renders_just_its_frame_again(rooms, tmp_path):
    room, _ = rooms
    poses, out = write_poses(tmp_path / "poses", WALK), tmp_path / "out"
    assert render(room, poses, out, "--width", "64").exit_code == 0
    before = {p.name: p.read_bytes() for p in out.glob("*-rgb.png")}
    moved = yaw_pose([-1.0, 1.5, -2.0], 120)
    np.savetxt(poses / "00001.txt", moved, fmt="%.6f")
    result = render(room, poses, out, "--width", "64")
    assert result.output.strip() == f"1 frames rendered, 3 already there: {out}"
    after = {p.name: p.read_bytes() for p in out.glob("*-rgb.png")}
    assert {n for n in before if before[n] != after[n]} == {"00001-rgb.png"}
    fresh = tmp_path / "fresh"  # the moved pose rendered on its own
    assert render(room, write_poses(tmp_path / "one", [moved]), fresh, "--width", "64").exit_code == 0
    assert after["00001-rgb.png"] == (fresh / "00000-rgb.png").read_bytes()
    np.testing.assert_allclose(np.loadtxt(out / "00001.txt"), moved, atol=1e-6)


# A writer of `store.atomic_write` stopped between writing its temporary file and renaming it into place: "die"
# exits there (as a SIGKILL mid-write leaves it), "wait" says so on stdout and blocks until its stdin closes.
_WRITER = """import os, sys
from pathlib import Path
from omnieqa import store
def stop(a, b):
    if sys.argv[2] == "die":
        os._exit(9)
    print("written", flush=True)
    sys.stdin.read()
    os._exit(0)
os.replace = stop
store.atomic_write(Path(sys.argv[1]), b"x" * 4096)
"""


def test_a_killed_renderers_temporary_file_is_swept_and_a_live_writers_kept(rooms, tmp_path):
    room, _ = rooms
    poses, out = write_poses(tmp_path / "poses", WALK), tmp_path / "out"
    assert render(room, poses, out, "--width", "64").exit_code == 0
    (out / "00002-rgb.png").unlink()  # the frame the killed renderer was writing
    died = subprocess.run([sys.executable, "-c", _WRITER, str(out / "00002-rgb.png"), "die"])
    assert died.returncode == 9
    (orphan,) = out.glob(".00002-rgb.png.*.tmp")
    live = subprocess.Popen([sys.executable, "-c", _WRITER, str(out / "00003-rgb.png"), "wait"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline() == "written\n"
        (kept,) = out.glob(".00003-rgb.png.*.tmp")
        result = render(room, poses, out, "--width", "64")
        assert result.output.strip() == f"1 frames rendered, 3 already there: {out}"
        assert not orphan.exists() and kept.exists()
    finally:
        live.stdin.close()
        live.wait()
    assert [p.name for p in out.glob(".*")] == [kept.name]


def test_a_wrong_up_is_warned_about_in_one_line(rooms, tmp_path):
    room, _ = rooms  # stored z-up, as HM3D; the cameras stand inside it, 3 m from its centre
    poses = write_poses(tmp_path / "poses", [yaw_pose([-3.0, 1.5, -3.0], 0), yaw_pose([3.0, 1.5, 4.0], 90)])
    right = render(room, poses, tmp_path / "right", "--width", "64")
    assert right.output.strip() == f"2 frames rendered, 0 already there: {tmp_path / 'right'}"
    wrong = render(room, poses, tmp_path / "wrong", "--width", "64", "--up", "y")
    assert wrong.exit_code == 0, wrong.output
    warning, done = wrong.output.strip().splitlines()
    assert re.fullmatch(r"warning: room\.glb: 2 of 2 cameras lie outside the scene's bounds and \d+% of the first "
                        r"camera's rays hit the scene; is --up y right\? \(try --up z: z for HM3D, y for standard "
                        r"glTF\)", warning), warning
    assert done == f"2 frames rendered, 0 already there: {tmp_path / 'wrong'}"


def _benchmark():
    spec = importlib.util.spec_from_file_location("render_benchmark",
                                                  Path(__file__).resolve().parents[1] / "benchmarks" / "render.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("face_size, height, width", [(3, 4, 8), (5, 9, 17), (7, 16, 32), (21, 33, 64),
                                                      (11, 40, 96), (41, 64, 128)])
def test_the_resampling_map_is_the_einsum_computation_it_replaced(face_size, height, width):
    reference = _benchmark().einsum_cube_to_equirect_map(face_size, height, width)
    cube_to_equirect_map.cache_clear()
    built = cube_to_equirect_map(face_size, height, width)
    for ours, theirs in [(built.x, reference.x), (built.y, reference.y), *zip(built.fixed, reference.fixed)]:
        np.testing.assert_array_equal(ours, theirs)


def test_the_resampling_map_is_built_without_every_faces_components_of_every_pixel():
    """What made the build take 8-25 s at 2048 px: a (6, H, W, 3) float64 array (18 H W doubles) and its copies.
    benchmarks/render.py prints the seconds."""
    import tracemalloc

    height, width = 256, 512
    cube_to_equirect_map.cache_clear()
    tracemalloc.start()
    try:
        cube_to_equirect_map(82, height, width)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 18 * height * width * 8


def test_each_render_commands_help_names_only_options_it_has():
    render_group = typer.main.get_command(app).commands["render"]
    for name, command in render_group.commands.items():
        own = {opt for p in command.params for opt in (*p.opts, *p.secondary_opts)} | {"--help"}
        text = " ".join([command.help or "", *(getattr(p, "help", None) or "" for p in command.params)])
        named = set(re.findall(r"--[a-z][a-z0-9-]*", text))
        assert named <= own, f"render {name}'s help names {sorted(named - own)}"
