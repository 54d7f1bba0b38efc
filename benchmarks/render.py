"""Rendering speed: equirectangular 2048x1024 frames of a generated textured scene of >= 500k triangles.

Prints seconds per frame split into rendering the six cube faces (moderngl on EGL: Mesa llvmpipe on CPUs, or the
GPU with --gpu), resampling them with `cubemap_to_equirect`, and PNG writing (cv2, zlib level 1, run-length
strategy), medians after a warm-up frame (which compiles the shaders, reported apart). The resampling map's build is
timed first, against the computation it replaced (every pixel turned into all six faces' axes by one einsum,
`einsum_cube_to_equirect_map`; tests/test_render.py checks both give the same map). PNG writing is compared in the
same process with zlib level 3 and with PIL's `Image.save`, the writer OpenEQA's extract-frames.py uses. Goal on 2
CPU cores: <= 1.5 s per frame, PNG writing under a quarter of it.

    python benchmarks/render.py [--frames 5] [--width 2048] [--gpu]
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from omnieqa.store import atomic_write
from omnieqa.projection import FACE_ANGLES, FACES, cubemap_to_equirect
from omnieqa.projection.geometry import camera_rotation, equirect_directions
from omnieqa.projection.maps import SamplingMap, _build, cube_to_equirect_map
from omnieqa.render import Rasterizer, face_size_for, load_scene
from omnieqa.render.episode_writer import encode_png
from omnieqa.render.synthetic import box_room


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def einsum_cube_to_equirect_map(face_size: int, out_h: int, out_w: int) -> SamplingMap:
    """`cube_to_equirect_map` (bilinear) as it was built before issue 24: a (6, H, W, 3) array of every pixel's
    components in every face's axes, then the face with the largest forward component."""
    d = equirect_directions(out_h, out_w)
    rotations = np.stack([camera_rotation(*FACE_ANGLES[f]) for f in FACES])
    local = np.einsum("hwc,fcr->fhwr", d, rotations)
    face = np.argmax(local[..., 2], axis=0)
    pick = np.take_along_axis(local, face[None, ..., None], axis=0)[0]
    a, b = pick[..., 0] / pick[..., 2], pick[..., 1] / pick[..., 2]
    col = np.clip((a + 1.0) / 2.0 * face_size - 0.5, 0, face_size - 1)
    row = np.clip((1.0 - b) / 2.0 * face_size - 0.5, 0, face_size - 1) + face * face_size
    return _build(col, row, (6 * face_size, face_size), "bilinear", wrap_columns=False)


def map_build_times(width: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """(wall, CPU) seconds to build the resampling map of a width x width / 2 frame: the einsum way, then ours.
    CPU time is printed beside wall time because a shared machine's load stretches the wall time."""
    face, height = face_size_for(width), width // 2

    def both(fn) -> tuple[float, float]:
        cpu = time.process_time()
        _, wall = timed(fn)
        return wall, time.process_time() - cpu

    old = both(lambda: einsum_cube_to_equirect_map(face, height, width))
    cube_to_equirect_map.cache_clear()
    return old, both(lambda: cube_to_equirect_map(face, height, width))


def frame_seconds(scene_path: Path, frames: int = 5, width: int = 2048, gpu: bool = False,
                  report=print) -> tuple[dict, np.ndarray]:
    """Median seconds per frame of rendering the six faces, resampling them to `width` x `width/2` and writing
    the PNG, after a warm-up frame (seconds under "warm-up"), with the renderer's name and the scene's size; and
    the last frame. The scene is generated at `scene_path` when missing."""
    if not scene_path.exists():
        # 6 walls of 100x100 quads (120k triangles) with 1024 px textures, 300 textured spheres (384k triangles)
        _, seconds = timed(lambda: box_room(scene_path, subdivisions=100, texture_size=1024, clutter=300))
        report(f"generated {scene_path} in {seconds:.1f} s")
    scene, load_s = timed(lambda: load_scene(scene_path))
    report(f"scene: {scene.triangles} triangles, {len(scene.batches)} textures, loaded in {load_s:.2f} s; "
           f"{os.cpu_count()} CPUs")
    rng = np.random.default_rng(0)
    face = face_size_for(width)
    with Rasterizer(scene, gpu=gpu) as raster:
        report(f"renderer: {raster.renderer}; faces {face}x{face} -> {width}x{width // 2}")
        renderer = raster.renderer
        out = Path(tempfile.mkdtemp())
        rows = []
        for k in range(frames + 1):
            pose = np.eye(4)
            pose[:3, :3], _ = cv2.Rodrigues(np.array([0.0, rng.uniform(-np.pi, np.pi), 0.0]))
            pose[:3, 3] = rng.uniform([-3, 1.2, -3], [3, 1.8, 3])
            faces, t_render = timed(lambda: raster.render_cube(pose, face))
            frame, t_resample = timed(lambda: cubemap_to_equirect(faces, width // 2, width))
            _, t_png = timed(lambda: atomic_write(out / f"{k:05d}-rgb.png", encode_png(frame)))
            if k == 0:
                warm_up = t_render + t_resample + t_png
                continue
            rows.append((t_render, t_resample, t_png))
    render_s, resample_s, png_s = (statistics.median(c) for c in zip(*rows))
    return {"renderer": renderer, "triangles": scene.triangles, "warm-up": warm_up, "render": render_s,
            "resample": resample_s, "png": png_s}, frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--width", type=int, default=2048)
    parser.add_argument("--gpu", action="store_true", help="require a GPU's EGL (fails on llvmpipe)")
    parser.add_argument("--scene", type=Path, default=Path(tempfile.gettempdir()) / "omnieqa-bench-room.glb")
    args = parser.parse_args()

    (old_wall, old_cpu), (new_wall, new_cpu) = map_build_times(args.width)
    print(f"resampling map build at {args.width} px wide: {new_wall:.3f} s wall, {new_cpu:.3f} s CPU (the einsum "
          f"it replaced: {old_wall:.3f} s wall, {old_cpu:.3f} s CPU)")
    seconds, frame = frame_seconds(args.scene, args.frames, args.width, args.gpu)
    print(f"warm-up frame (shaders, resampling map): {seconds['warm-up']:.2f} s")
    render_s, resample_s, png_s = seconds["render"], seconds["resample"], seconds["png"]
    total = render_s + resample_s + png_s
    print(f"per frame (median of {args.frames}): render {render_s:.3f} s + resample {resample_s:.3f} s + "
          f"PNG {png_s:.3f} s = {total:.3f} s")
    print(f"goal <= 1.5 s per frame: {'met' if total <= 1.5 else 'NOT met'}; PNG share {png_s / total:.0%} "
          f"(goal < 25%)")

    from PIL import Image

    def median_s(fn) -> float:
        return statistics.median(timed(fn)[1] for _ in range(5))

    bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
    level3 = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ours, zlib3 = median_s(lambda: encode_png(frame)), median_s(lambda: cv2.imencode(".png", bgr, level3))
    pil = median_s(lambda: Image.fromarray(frame).save(io.BytesIO(), format="PNG"))
    size_ours, size_3 = len(encode_png(frame)), len(cv2.imencode(".png", bgr, level3)[1])
    print(f"PNG encode (median of 5): ours {ours:.3f} s, {size_ours / 1e6:.2f} MB; zlib level 3 {zlib3:.3f} s "
          f"({zlib3 / ours:.1f}x ours), {size_3 / 1e6:.2f} MB; PIL as OpenEQA {pil:.3f} s ({pil / ours:.1f}x ours)")


if __name__ == "__main__":
    main()
