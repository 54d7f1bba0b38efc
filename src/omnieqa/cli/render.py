"""`omnieqa render scene`, `openeqa` and `check`: HM3D scenes rendered at OpenEQA's poses."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config.parts import EnginePart, RenderPart, RunPart
from ..errors import resumable
from .app import app, parse_shard, show_progress, user_errors, warn
from .options import pick, required, takes

render_app = typer.Typer(no_args_is_help=True, help="Render HM3D scenes at OpenEQA's poses (equirectangular "
                                                    "episodes), and check renders against OpenEQA's frames.")
app.add_typer(render_app, name="render")
_FRAMES = ("width", "up", "perspective", "hfov", "gpu", "overwrite")  # how every rendered frame is made


def _frame_spec(render: RenderPart):
    from ..render.rasterizer import FrameSpec, parse_size

    return FrameSpec(width=render.width, perspective=parse_size(render.perspective) if render.perspective else None,
                     hfov=render.hfov)


@render_app.command("scene")
@user_errors
@resumable()
@takes(render=pick(RenderPart, "poses", *_FRAMES), run=pick(RunPart, "out", "quiet"))
def render_scene_cmd(scene: Path = typer.Argument(..., help="Scene file (.glb from hm3d-val-glb-v0.2, or any glTF "
                                                            "trimesh reads)."), *, render: RenderPart, run: RunPart):
    """Render one frame per pose into --out (an episode folder: NNNNN-rgb.png and NNNNN.txt); finished frames are
    skipped, so a re-run resumes (with the settings recorded in --out's render.json), and a frame whose pose changed
    is rendered again."""
    from ..render.openeqa import render_scene
    from ..render.scene import check_up

    out = required(run.out, "--out")
    written, skipped = render_scene(scene, render.poses, out, _frame_spec(render), check_up(render.up), render.gpu,
                                    show_progress=show_progress(run.quiet), overwrite=render.overwrite, report=warn)
    typer.echo(f"{written} frames rendered, {skipped} already there: {out}")


@render_app.command("openeqa")
@user_errors
@resumable()
@takes(render=pick(RenderPart, "states_root", "scenes_root", "episode", *_FRAMES), engine=pick(EnginePart, "shard"),
       run=pick(RunPart, "out", "quiet"))
def render_openeqa_cmd(*, render: RenderPart, engine: EnginePart, run: RunPart):
    """Render every HM3D episode of OpenEQA's question set from its state files into --out, a frames root for
    hm3d-v0/<episode>/ (resumable, shardable)."""
    from ..render.openeqa import render_openeqa
    from ..render.scene import check_up

    out = required(run.out, "--out")
    summary = render_openeqa(render.states_root, render.scenes_root, out, _frame_spec(render), render.episode or [],
                             parse_shard(engine.shard), check_up(render.up), render.gpu,
                             show_progress=show_progress(run.quiet), report=warn, overwrite=render.overwrite)
    typer.echo(f"{summary.episodes} episodes: {summary.written} frames rendered, {summary.skipped} already there, "
               f"{sum(map(len, summary.missing_scenes.values())) + len(summary.missing_states)} episodes missing: "
               f"{out}")


@render_app.command("check")
@user_errors
@takes(render=pick(RenderPart, "scenes_root", "frames", "up", "gpu", "hfov"))
def render_check_cmd(episode: Path = typer.Argument(..., help="An OpenEQA episode extracted with poses "
                                                              "(NNNNN-rgb.png, NNNNN.txt)."), *, render: RenderPart):
    """Render OpenEQA's own frames at their poses and print PSNR and SSIM against them."""
    import numpy as np

    from ..render.check import check_episode
    from ..render.scene import check_up

    results = check_episode(episode, render.scenes_root, render.frames, check_up(render.up), render.hfov, render.gpu)
    for r in results:
        typer.echo(f"{r.number:05d}  PSNR {r.psnr:6.2f} dB  SSIM {r.ssim:.4f}")
    typer.echo(f"mean over {len(results)} frames: PSNR {np.mean([r.psnr for r in results]):.2f} dB, "
               f"SSIM {np.mean([r.ssim for r in results]):.4f}")
