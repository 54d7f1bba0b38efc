"""OpenEQA's HM3D episodes rendered from their poses: `<states-root>/hm3d-v0/<episode>/NNNNN.pkl` (agent states)
or `NNNNN.txt` (the pose files OpenEQA's `extract-frames.py` wrote) -> `<out>/hm3d-v0/<episode>/NNNNN-rgb.png` +
`NNNNN.txt`, the frames root `omnieqa eval run` reads.

An episode of pose files alone takes its scene from its name (`000-hm3d-BFRyYbPCCPE` -> BFRyYbPCCPE). The state
files carry the scene path of OpenEQA's cluster (`/datasets01/hm3d/090121/val/00862-LT9Jq6dN3Ea/
LT9Jq6dN3Ea.basis.glb`, open-eqa issue #26); scenes are found under `--scenes-root` by name (`LT9Jq6dN3Ea.glb`
anywhere below it, as in the `hm3d-val-glb-v0.2` download).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..evaluation.openeqa import by_episode, load_questions, shard_episodes
from ..progress import progress_bar
from .episode_writer import check_settings, pending, render_settings, start_folder, write_frame
from .errors import RenderError
from .poses import POSE_FILE, read_pose_folder, read_state
from .rasterizer import FrameSpec, Rasterizer
from .scene import Scene, check_scene_file, load_scene, scene_files

#: the share of a camera's rays that must hit the scene; a camera in a room sees walls everywhere
MIN_HIT_FRACTION = 0.5


def scene_name(scene_id: str) -> str:
    """'.../00862-LT9Jq6dN3Ea/LT9Jq6dN3Ea.basis.glb' -> 'LT9Jq6dN3Ea'."""
    return Path(scene_id.replace("\\", "/")).name.split(".", 1)[0]


def index_scenes(scenes_root: str | Path) -> dict[str, Path]:
    """Scene name -> GLB file under scenes_root (plain `.glb` preferred over `.basis.glb`)."""
    root = Path(scenes_root)
    if not root.is_dir():
        raise RenderError(root, "scenes root folder not found")
    index: dict[str, Path] = {}
    for path in sorted(root.rglob("*.glb")):
        name = path.name.split(".", 1)[0]
        if name not in index or index[name].name.lower().endswith(".basis.glb"):
            index[name] = path
    return index


def find_scene(index: dict[str, Path], scene_id: str) -> Path | None:
    """The scene file of a state file's scene_id, None when missing; a RenderError for a `.basis.glb`."""
    path = index.get(scene_name(scene_id))
    return None if path is None else check_scene_file(path)


@dataclass
class OpenEQASummary:
    written: int = 0
    skipped: int = 0
    episodes: int = 0
    missing_scenes: dict[str, list[str]] = field(default_factory=dict)  # scene name -> episodes
    missing_states: list[str] = field(default_factory=list)


def up_warning(scene: Scene, rasterizer: Rasterizer, poses: Sequence[np.ndarray], up: str) -> str | None:
    """A warning line when the scene's axes look wrong for the poses: cameras outside the scene's bounds, or most
    rays of the first camera hitting nothing; None when neither (cameras inside a room see it all round)."""
    low, high = scene.bounds()
    positions = np.array([np.asarray(p)[:3, 3] for p in poses])
    outside = int(np.count_nonzero(np.any((positions < low) | (positions > high), axis=1)))
    hit = rasterizer.hit_fraction(poses[0])
    if not outside and hit >= MIN_HIT_FRACTION:
        return None
    other = "y" if up == "z" else "z"
    return (f"warning: {scene.path.name}: {outside} of {len(poses)} cameras lie outside the scene's bounds and "
            f"{hit:.0%} of the first camera's rays hit the scene; is --up {up} right? (try --up {other}: z for "
            "HM3D, y for standard glTF)")


def episode_scene_id(folder: Path) -> str | None:
    """The scene of an OpenEQA episode folder: a state file's scene_id when it holds `NNNNN.pkl` files, else the
    HM3D id in its name (`000-hm3d-BFRyYbPCCPE` -> BFRyYbPCCPE) when it holds `NNNNN.txt` pose files; None when
    it holds neither."""
    states = sorted(folder.glob("[0-9]*.pkl"))
    if states:
        return read_state(states[0]).scene_id
    if any(POSE_FILE.match(p.name) for p in folder.glob("[0-9]*.txt")):
        return folder.name.rsplit("-", 1)[-1]
    return None


#: frames by scene: scene file -> [(episode, [(frame number, 4x4 camera-to-world pose)])]
SceneJobs = dict[Path, list[tuple[str, list]]]


def render_openeqa(states_root: str | Path, scenes_root: str | Path, out_root: str | Path, spec: FrameSpec,
                   episodes: Sequence[str] | None = None, shard: tuple[int, int] = (0, 1), up: str = "z",
                   gpu: bool = False, show_progress: bool = True,
                   report: Callable[[str], None] = print, overwrite: bool = False) -> OpenEQASummary:
    """Render the HM3D episodes of the shipped question set (or `episodes`), this shard's share of them.

    Resumable (`episode_writer`: an episode folder rendered with other settings is refused before anything is
    rendered, unless `overwrite`); a missing scene or state folder is reported once (with the episodes and
    questions it affects) and its episodes are skipped. Raises RenderError when none of the episodes can be
    rendered. `report` gets the one-line notes and warnings (a scene whose --up looks wrong).
    """
    states_root, out_root = Path(states_root), Path(out_root)
    if not states_root.is_dir():
        raise RenderError(states_root, "states root folder not found")
    if out_root.resolve() == states_root.resolve():  # OpenEQA's own NNNNN-rgb.png there would count as done
        raise RenderError(out_root, "--out must differ from --states-root (OpenEQA's own frames live there)")
    questions = by_episode(load_questions("hm3d"))
    wanted = list(episodes) if episodes else list(questions)
    unknown = [e for e in wanted if e not in questions and not (states_root / e).is_dir()]
    if unknown:
        raise RenderError(states_root, f"episode {unknown[0]} is neither in OpenEQA's HM3D question set nor a "
                                       "folder here (episodes look like hm3d-v0/000-hm3d-BFRyYbPCCPE)")
    summary = OpenEQASummary()
    jobs = _scene_jobs(shard_episodes(wanted, shard), states_root, index_scenes(scenes_root), summary)
    _report_missing(summary, questions, states_root, scenes_root, report)
    if not jobs:
        raise RenderError(scenes_root, "none of the selected episodes has both its state files and its scene here")
    settings = {scene: render_settings(spec, up, scene_files(scene)) for scene in jobs}
    todo = []
    for scene, eps in jobs.items():
        for episode, poses in eps:
            check_settings(out_root / episode, settings[scene], overwrite)  # every folder before any frame
            todo += [(scene, episode, number, pose) for number, pose in pending(out_root / episode, poses, overwrite)]
    summary.episodes = sum(len(eps) for eps in jobs.values())
    summary.skipped = sum(len(poses) for eps in jobs.values() for _, poses in eps) - len(todo)
    summary.written = _render_frames(todo, jobs, settings, out_root, spec, up, gpu, overwrite, show_progress, report)
    return summary


def _scene_jobs(episodes: Sequence[str], states_root: Path, index: dict[str, Path],
                summary: OpenEQASummary) -> SceneJobs:
    """The episodes' poses grouped by scene file; episodes without states or scene are noted in `summary`."""
    jobs: SceneJobs = {}
    for episode in episodes:
        scene_id = episode_scene_id(states_root / episode)
        if scene_id is None:
            summary.missing_states.append(episode)
            continue
        scene = find_scene(index, scene_id)
        if scene is None:
            summary.missing_scenes.setdefault(scene_name(scene_id), []).append(episode)
            continue
        jobs.setdefault(scene, []).append((episode, read_pose_folder(states_root / episode)))
    return jobs


def _report_missing(summary: OpenEQASummary, questions: dict, states_root: Path, scenes_root: str | Path,
                    report: Callable[[str], None]) -> None:
    """One line per missing scene and one for the episodes without state files, with the questions affected."""
    for name, eps in summary.missing_scenes.items():
        n_questions = sum(len(questions.get(e, [])) for e in eps)
        report(f"scene {name} not found under {scenes_root}: skipping {len(eps)} episodes ({', '.join(eps)}), "
               f"{n_questions} questions")
    if summary.missing_states:
        n_questions = sum(len(questions.get(e, [])) for e in summary.missing_states)
        report(f"no state or pose files under {states_root} for {len(summary.missing_states)} episodes "
               f"({', '.join(summary.missing_states)}), {n_questions} questions")


def _render_frames(todo: Sequence[tuple], jobs: SceneJobs, settings: dict[Path, dict], out_root: Path,
                   spec: FrameSpec, up: str, gpu: bool, overwrite: bool, show_progress: bool,
                   report: Callable[[str], None]) -> int:
    """Render the `todo` frames (scene, episode, number, pose), grouped by scene so each scene loads once;
    returns how many were written."""
    rasterizer: Rasterizer | None = None
    current: Path | None = None
    started: set[str] = set()
    written = 0
    try:
        for scene, episode, number, pose in progress_bar(todo, len(todo), "rendering", show_progress):
            if scene != current:
                if rasterizer is not None:
                    rasterizer.release()
                loaded = load_scene(scene, up)
                rasterizer, current = Rasterizer(loaded, gpu), scene
                warning = up_warning(loaded, rasterizer, [p for _, poses in jobs[scene] for _, p in poses], up)
                if warning:
                    report(warning)
            out = out_root / episode
            if episode not in started:
                start_folder(out, settings[scene], overwrite)
                started.add(episode)
            write_frame(out, number, pose, lambda p: spec.render(rasterizer, p))
            written += 1
    finally:
        if rasterizer is not None:
            rasterizer.release()
    return written


def render_scene(scene: str | Path, poses: str | Path, out: str | Path, spec: FrameSpec, up: str = "z",
                 gpu: bool = False, show_progress: bool = True, overwrite: bool = False,
                 report: Callable[[str], None] = print) -> tuple[int, int]:
    """Render one scene at every pose of a folder into an episode folder; (written, skipped) frames.

    Every pose, the scene file and the folder's recorded settings are checked before anything is written;
    `report` gets a warning line when --up looks wrong for the poses."""
    pose_list = read_pose_folder(poses)
    out = Path(out)
    settings = render_settings(spec, up, scene_files(scene))
    check_settings(out, settings, overwrite)
    todo = pending(out, pose_list, overwrite)
    if not todo:
        return 0, len(pose_list)
    loaded = load_scene(scene, up)
    with Rasterizer(loaded, gpu) as rasterizer:
        warning = up_warning(loaded, rasterizer, [p for _, p in pose_list], up)
        if warning:
            report(warning)
        start_folder(out, settings, overwrite)
        for number, pose in progress_bar(todo, len(todo), "rendering", show_progress):
            write_frame(out, number, pose, lambda p: spec.render(rasterizer, p))
    return len(todo), len(pose_list) - len(todo)
