"""Projection speed: one 2048x1024 RGB frame -> six 512x512 bilinear faces, against peers in the same process.

Prints median milliseconds per frame after warm-up for omnieqa (OpenCV fixed-point map), py360convert `e2c` and
equilib `equi2cube` (when installed), the ratios, the memory-bandwidth floor (read the frame once and write the
faces once at this machine's copy bandwidth, measured here), the torch batch path for 32 frames, and decoding.

    python benchmarks/projection.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from omnieqa.images import read_image, write_image
from omnieqa.projection import equirect_to_cubemap

REPO = Path(__file__).resolve().parent.parent
FRAME = REPO / "tests" / "data" / "labelled_faces_2048x1024.png"
PHOTO = REPO / "examples" / "sample_episode" / "01_bedroom.jpg"


def median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def copy_bandwidth_gbs(n_bytes: int = 256 << 20, repeats: int = 7) -> float:
    """Bytes moved per second (read + write) by a large memcpy, GB/s."""
    src = np.ones(n_bytes, np.uint8)
    dst = np.empty_like(src)
    ms = median_ms(lambda: np.copyto(dst, src), repeats)
    return 2 * n_bytes / (ms / 1000) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()
    photo = cv2.resize(read_image(PHOTO), (2048, 1024), interpolation=cv2.INTER_CUBIC)
    face = 512
    print(f"2048x1024 RGB -> 6 x {face}x{face} bilinear faces; OpenCV threads: {cv2.getNumThreads()}; "
          f"median of {args.repeats} after warm-up")
    rows = []
    ours = median_ms(lambda: equirect_to_cubemap(photo, face), args.repeats)
    rows.append(("omnieqa (cv2.remap, cached fixed-point map)", ours))
    from omnieqa.projection.maps import cubemap_map

    smap = cubemap_map(1024, 2048, face, "bilinear")
    float_ms = median_ms(lambda: cv2.remap(photo, smap.x, smap.y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP),
                         args.repeats)
    rows.append(("omnieqa map as float32 (cv2.remap)", float_ms))
    import py360convert

    p360 = median_ms(lambda: py360convert.e2c(photo, face_w=face, mode="bilinear", cube_format="dict"),
                     max(3, args.repeats // 3))
    rows.append(("py360convert e2c", p360))
    try:
        from equilib import equi2cube

        chw = np.ascontiguousarray(photo.transpose(2, 0, 1))
        rots = {"roll": 0.0, "pitch": 0.0, "yaw": 0.0}
        eq_ms = median_ms(lambda: equi2cube(chw, rots, w_face=face, cube_format="dict", mode="bilinear"),
                          max(3, args.repeats // 3))
        rows.append(("equilib equi2cube (numpy)", eq_ms))
    except ImportError:
        print("equilib: not installed (pip install pyequilib) - skipped")
    bw = copy_bandwidth_gbs()
    moved = photo.nbytes + 6 * face * face * 3
    floor = moved / (bw * 1e9) * 1000
    print(f"\n{'method':48s} {'ms/frame':>9s} {'omnieqa is x faster':>20s}")
    for name, ms in rows:
        print(f"{name:48s} {ms:9.2f} {ms / ours:20.1f}")
    print(f"{'memory-bandwidth floor':48s} {floor:9.2f} {'(omnieqa at ' + format(ours / floor, '.1f') + 'x floor)':>20s}")
    print(f"copy bandwidth {bw:.1f} GB/s (read + write); a frame moves {moved / 1e6:.1f} MB")

    import torch

    from omnieqa.projection import project_cubemap_batch

    frames = torch.from_numpy(np.stack([photo] * args.batch))
    batch_ms = median_ms(lambda: project_cubemap_batch(frames, face), 3, warmup=1)
    print(f"\ntorch path (grid_sample, CPU, {torch.get_num_threads()} threads): batch of {args.batch} frames "
          f"{batch_ms:.0f} ms = {batch_ms / args.batch:.2f} ms/frame")

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        png = write_image(Path(tmp) / "f.png", photo)
        jpg = Path(tmp) / "f.jpg"
        cv2.imwrite(str(jpg), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        print(f"\ndecode 2048x1024 ({'file':5s})  {'ms':>7s}")
        print(f"PNG  ({png.stat().st_size / 1e6:.1f} MB)       {median_ms(lambda: read_image(png), args.repeats):7.2f}")
        for reduce in (1, 2, 4):
            ms = median_ms(lambda: read_image(jpg, reduce=reduce), args.repeats)
            print(f"JPEG ({jpg.stat().st_size / 1e6:.1f} MB) 1/{reduce}    {ms:7.2f}")


if __name__ == "__main__":
    main()
