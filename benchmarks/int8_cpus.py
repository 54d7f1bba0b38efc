"""lite's int8 model on a CPU without VNNI, emulated: the same features as on this machine, where ONNX Runtime's
default session computes others.

On x86 without VNNI (AVX2, AVX-512 before Cascade Lake), ONNX Runtime's fast uint8 x int8 kernels add pairs of
products in 16 bits with saturation (VPMADDUBSW); on such CPUs (`lite_vision.saturating_int8_cpu`) lite's sessions
(`lite_vision.OnnxModel`) set `session.x64quantprecision`, which makes it use exact kernels. This runs the int8
model on the views it is calibrated and checked on, natively and under `qemu-x86_64 -cpu MODEL` (user-mode
emulation, Debian's qemu-user; QEMU emulates AVX2 but not AVX-512, so its Haswell is a CPU without VNNI), in ONNX
Runtime's default session and in lite's, and prints for each the pooled-feature cosine to the fp32 export run here,
how many views keep fp32's top-1 class, and the largest difference from the features lite's session computes on this
machine.

    python benchmarks/int8_cpus.py [--views 20] [--cpu Haswell]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

SESSIONS = ("ONNX Runtime default", "lite (OnnxModel)")


def child(int8: str, pixels: str, out: str) -> None:
    """Run the int8 model on the saved pixels in both sessions on this (possibly emulated) CPU; save the outputs
    and whether NumPy's CPUID dispatch found VNNI here."""
    from omnieqa.onnx_cpu import OnnxSession, cpu_features, import_onnxruntime  # lite's session, without torch

    ort = import_onnxruntime()

    px = np.load(pixels)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    default = ort.InferenceSession(int8, options, providers=["CPUExecutionProvider"]).run(None, {"pixels": px})
    lite = OnnxSession(Path(int8), threads=1).run(px)
    np.savez(out, p0=default[0], f0=default[1], p1=lite[0], f1=lite[1], vnni=cpu_features().get("AVX512VNNI", False))


def outputs(int8: Path, pixels: np.ndarray, folder: Path, cpus=(None,)) -> list[dict[str, np.ndarray]]:
    """`child`'s outputs for `pixels` on each of `cpus`: None runs here, a name under `qemu-x86_64 -cpu name`."""
    saved = folder / "pixels.npy"
    np.save(saved, pixels)
    runs = []
    for cpu in cpus:
        out = folder / f"{cpu or 'native'}.npz"
        prefix = [] if cpu is None else ["qemu-x86_64", "-cpu", cpu]
        # QEMU warns on stderr about each host CPUID bit it cannot emulate
        subprocess.run(prefix + [sys.executable, __file__, "--child", str(int8), str(saved), str(out)],
                       check=True, stderr=subprocess.DEVNULL if cpu else None)
        runs.append(dict(np.load(out)))
    return runs


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, default=20, help="calibration views to run (at most 20) [default: 20]")
    parser.add_argument("--cpu", default="Haswell", help="QEMU CPU model without VNNI [default: Haswell]")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(*args.child)
        return 0
    if shutil.which("qemu-x86_64") is None:
        print("needs qemu-x86_64 (Debian: apt-get install qemu-user)", file=sys.stderr)
        return 2

    import torch

    from omnieqa.store import default_cache_dir
    from omnieqa.models.lite_vision import INPUT_SIZE, calibration_pixels, files_digest, load_vision, weights_path

    cache, digest = default_cache_dir(), files_digest([weights_path()])
    fp32, int8 = (load_vision(torch.device("cpu"), digest, cache, backend) for backend in ("onnx", "int8"))
    pixels = calibration_pixels(INPUT_SIZE)[:args.views]
    expected = fp32.run(pixels)
    with tempfile.TemporaryDirectory() as tmp:
        runs = dict(zip(("this machine", f"qemu -cpu {args.cpu}"),
                        outputs(int8.path, pixels, Path(tmp), (None, args.cpu))))
    here = runs["this machine"]
    print(f"{len(pixels)} calibration views, {int8.path.name}; cosine and top-1 against the fp32 export run here")
    print(f"{'CPU':<20} {'VNNI':>4}  {'session':<21} {'cosine min':>10} {'mean':>6} {'top-1':>6} "
          f"{'max |diff| to lite here':>24}")
    for name, r in runs.items():
        for s, session in enumerate(SESSIONS):
            c = cosine(r[f"f{s}"], expected[1])
            same = int((r[f"p{s}"].argmax(1) == expected[0].argmax(1)).sum())
            diff = np.abs(r[f"f{s}"] - here["f1"]).max()
            print(f"{name:<20} {'yes' if r['vnni'] else 'no':>4}  {session:<21} {c.min():>10.3f} {c.mean():>6.3f} "
                  f"{f'{same}/{len(pixels)}':>6} {diff:>24.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
