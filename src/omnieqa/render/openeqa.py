"""OpenEQA's HM3D episodes rendered from their state files: `<states-root>/hm3d-v0/<episode>/NNNNN.pkl` ->
`<out>/hm3d-v0/<episode>/NNNNN-rgb.png` + `NNNNN.txt`, the frames root `omnieqa eval run` reads.

The state files carry the scene path of OpenEQA's cluster (`/datasets01/hm3d/090121/val/00862-LT9Jq6dN3Ea/
LT9Jq6dN3Ea.basis.glb`, open-eqa issue #26); scenes are found under `--scenes-root` by name (`LT9Jq6dN3Ea.glb`
anywhere below it, as in the `hm3d-val-glb-v0.2` download).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from ..evaluation.openeqa import by_episode, load_questions, shard_episodes
from ..progress import progress_bar
from .episode_writer import frame_path, write_frame
from .errors import RenderError
from .poses import read_pose_folder, read_state
from .rasterizer import FrameSpec, Rasterizer
from .scene import check_scene_file, load_scene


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


def _first_state(folder: Path) -> Path | None:
    states = sorted(folder.glob("[0-9]*.pkl"))
    return states[0] if states else None


def render_openeqa(states_root: str | Path, scenes_root: str | Path, out_root: str | Path, spec: FrameSpec,
                   episodes: Sequence[str] | None = None, shard: tuple[int, int] = (0, 1), up: str = "z",
                   gpu: bool = False, show_progress: bool = True,
                   report: Callable[[str], None] = print) -> OpenEQASummary:
    """Render the HM3D episodes of the shipped question set (or `episodes`), this shard's share of them.

    Resumable; a missing scene or state folder is reported once (with the episodes and questions it affects) and
    its episodes are skipped. Raises RenderError when none of the episodes can be rendered.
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
    index = index_scenes(scenes_root)
    summary = OpenEQASummary()
    jobs: dict[Path, list[tuple[str, list]]] = {}
    for episode in shard_episodes(wanted, shard):
        first = _first_state(states_root / episode)
        if first is None:
            summary.missing_states.append(episode)
            continue
        scene_id = read_state(first).scene_id
        scene = find_scene(index, scene_id)
        if scene is None:
            summary.missing_scenes.setdefault(scene_name(scene_id), []).append(episode)
            continue
        jobs.setdefault(scene, []).append((episode, read_pose_folder(states_root / episode)))
    for name, eps in summary.missing_scenes.items():
        n_questions = sum(len(questions.get(e, [])) for e in eps)
        report(f"scene {name} not found under {scenes_root}: skipping {len(eps)} episodes ({', '.join(eps)}), "
               f"{n_questions} questions")
    if summary.missing_states:
        n_questions = sum(len(questions.get(e, [])) for e in summary.missing_states)
        report(f"no state files under {states_root} for {len(summary.missing_states)} episodes "
               f"({', '.join(summary.missing_states)}), {n_questions} questions")
    if not jobs:
        raise RenderError(scenes_root, "none of the selected episodes has both its state files and its scene here")
    todo = [(scene, episode, number, pose) for scene, eps in jobs.items() for episode, poses in eps
            for number, pose in poses]
    summary.episodes = sum(len(eps) for eps in jobs.values())
    rasterizer: Rasterizer | None = None
    current: Path | None = None
    try:
        for scene, episode, number, pose in progress_bar(todo, len(todo), "rendering", show_progress):
            out = out_root / episode
            if frame_path(out, number).exists():
                summary.skipped += 1
                continue
            if scene != current:  # frames are grouped by scene: each scene is loaded once
                if rasterizer is not None:
                    rasterizer.release()
                rasterizer, current = Rasterizer(load_scene(scene, up), gpu), scene
            summary.written += write_frame(out, number, pose, lambda p: spec.render(rasterizer, p))
    finally:
        if rasterizer is not None:
            rasterizer.release()
    return summary


def render_scene(scene: str | Path, poses: str | Path, out: str | Path, spec: FrameSpec, up: str = "z",
                 gpu: bool = False, show_progress: bool = True) -> tuple[int, int]:
    """Render one scene at every pose of a folder into an episode folder; (written, skipped) frames."""
    pose_list = read_pose_folder(poses)  # every pose is checked before anything is rendered
    out = Path(out)
    todo = [(n, p) for n, p in pose_list if not frame_path(out, n).exists()]
    if not todo:
        return 0, len(pose_list)
    with Rasterizer(load_scene(scene, up), gpu) as rasterizer:
        for number, pose in progress_bar(todo, len(todo), "rendering", show_progress):
            write_frame(out, number, pose, lambda p: spec.render(rasterizer, p))
    return len(todo), len(pose_list) - len(todo)
