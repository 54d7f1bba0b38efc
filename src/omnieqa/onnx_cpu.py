"""ONNX Runtime sessions on the CPU, and what decides their int8 kernels: lite's exports run in them. No torch here
(nor `omnieqa.models`, which imports it), so that a process that needs only a session starts in seconds, even one
emulated under qemu-user (`benchmarks/int8_cpus.py`, where importing torch takes minutes)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np


def cpu_features() -> dict[str, bool]:
    """NumPy's CPUID dispatch table of this CPU ({"AVX2": True, "AVX512VNNI": False, ...}): what the running code
    can use, so an emulated CPU's features, not its host's."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # NumPy 1.x
        from numpy.core._multiarray_umath import __cpu_features__
    return dict(__cpu_features__)


def saturating_int8_cpu(machine: str | None = None, features: dict[str, bool] | None = None) -> bool:
    """Whether ONNX Runtime's fast uint8 x int8 kernels saturate on this CPU: x86 without AVX-512 VNNI (AVX2,
    AVX-512 before Cascade Lake), where they add pairs of products in 16 bits (VPMADDUBSW). On an emulated
    Haswell they took the int8 model's pooled cosine to fp32 on the calibration views to 0.699 at least and 0.856
    on average (0.903 and 0.955 here), which the int8 check refuses; with exact kernels it computes this machine's
    features bit for bit (`benchmarks/int8_cpus.py`). `features` (default `cpu_features()`) does not show the
    256-bit AVX-VNNI: such CPUs get the exact kernels, right but slower."""
    if (machine or platform.machine()).lower() not in ("x86_64", "amd64"):
        return False
    return not (cpu_features() if features is None else features).get("AVX512VNNI", False)


def import_onnxruntime():
    """The onnxruntime module, imported with its telemetry off: its recent Linux and macOS builds (1.32 here)
    upload a process event to Microsoft and keep a device id under ~/.cache, outside the cache and the machine,
    unless ORT_DISABLE_TELEMETRY is set before it loads (a user's own setting wins)."""
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    import onnxruntime

    return onnxruntime


class OnnxSession:
    """An exported model in an ONNX Runtime session on the CPU, with exact int8 kernels where the fast ones
    saturate; `run` takes and gives NumPy arrays."""

    def __init__(self, path: Path, threads: int):
        ort = import_onnxruntime()

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        # Spinning worker threads would steal the cores from torch (MiniLM, projection) between runs.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        # On x86 without VNNI the fast uint8 x int8 kernels saturate (`saturating_int8_cpu`); this makes ONNX
        # Runtime use exact ones there. Where VNNI is they are exact already, and the option would only halve
        # the int8 model's speed (47.6 against 21.3 ms per view on one thread here, the same bits).
        if saturating_int8_cpu():
            options.add_session_config_entry("session.x64quantprecision", "1")
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def run(self, pixels: np.ndarray) -> list[np.ndarray]:
        """[probabilities (N, 1000), pooled (N, 1280)] of float32 pixels (N, 3, S, S)."""
        return self.session.run(None, {"pixels": np.ascontiguousarray(pixels, dtype=np.float32)})
