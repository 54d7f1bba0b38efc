"""Every GPU measurement in one command (`make bench-gpu`): the CUDA paths checked against the CPU first, then one
table, also written as JSON with nvidia-smi's line for the card.

    python benchmarks/gpu.py [--out runs/bench-gpu.json] [--budget 480]
    python benchmarks/gpu.py --smoke       # the rows with the tiny models and small inputs, on CUDA or the CPU

1. What was found: torch, `torch.cuda.is_available()`, the card (nvidia-smi's line, or null), missing modules.
2. Correctness, on the tiny test models, each device path against its CPU reference (on a machine without CUDA
   the same code on CPU fallbacks: the torch projection and the fp16 vision encoder on the CPU, the engine's
   memory against the serial build). A failure stops the script with the difference printed (exit 1):
   - projection: the torch projection (`grid_sample`) against OpenCV's on the sample episode's frames: equal
     within rounding (99th percentile of the difference <= 1 grey level, at most 8 anywhere: OpenCV samples at
     1/32 px, as tests/test_layouts.py bounds it);
   - BLIP-2 scores: fp16 vision, fp32 after (TF32 Q-Former matmuls on a GPU, the default there) against fp32 on
     the CPU: match probability within PROBABILITY_TOL, score within SCORE_TOL, and the same top-5 for every
     question whose fp32 5th and 6th scores lie more than twice SCORE_TOL apart (closer ones may swap within
     the tolerance; at least one must be that far apart);
   - ingest: the pipelined engine's memory of an fp32 model on the device (TF32 off, OpenCV projection, so only
     the device's arithmetic differs) against the serial CPU build: the same views, frame hashes, keys, dtypes
     and shapes, every value within MEMORY_TOL of the largest.
3. The rows, each group in a child process with its own cap (a group that reaches it is killed with its
   children, its rows print "cut at N s", and the next group starts; one that fails prints "failed: <its last
   line>" and the script exits 1 after the table), all within --budget seconds (480: the caps, sized for one
   H100, sum to it):
   - card: fp16/bf16/TF32 matmul rate and device copy bandwidth, measured: the bounds the other rows print
     (FLOPs counted by selection_latency.real_size_flops, or 2 x parameters x tokens, at the measured rate;
     bytes of weights at the copy bandwidth);
   - setup: the real-size blip2-itm-vit-g-coco architecture written with random weights;
   - selection per question on a warm memory of 1020 views (170 synthetic 2048x1024 frames) with `ours`: ITM
     scoring (bound: its Q-Former FLOPs in TF32), DAGS, materialisation, and their sum, against the paper's
     Table S4 (4 H100); with `shortlist=256` (ITC ranks all views, ITM on 256) against ITM on all; refinement
     (`ours-refine`) on the same memory against `ours`;
   - ingest frames/s of decode -> torch projection on the GPU -> ViT-g encode, pipelined, against the encode
     alone (issue 13's goal: >= 0.9x; bound: ViT-g's FLOPs in fp16), `benchmarks/ingest.py`'s measurement;
   - the answerer: the Qwen2-VL-7B architecture, random bf16 weights, 128 tokens from five 512 px views through
     `hf:local:<folder>` (`benchmarks/answer_latency.py`), against the paper's 2.72 s; prefill against its bf16
     bound, each decoded token against the weights' bytes at the copy bandwidth;
   - one LoRA step of the real-size BLIP-2 at the paper's batch 16, peak memory (`benchmarks/train_step.py`);
   - render: `omnieqa render scene` at 2048x1024 on the GPU's EGL, and `benchmarks/render.py`'s split (no
     NVIDIA EGL: said, and the script goes on);
   - lite on CUDA (torch), against lite on the CPU; ONNX Runtime's CUDA provider when it is installed.
Without CUDA every row is "skipped: no CUDA" and the script exits 0 once the correctness part passes. With
--smoke the rows run with the tiny models and small inputs on this machine's device, to show the script's rows
work before a GPU is at hand (their numbers mean nothing; --cap-scale lengthens the caps for a CPU). Weights are
random, configs written here, frames made from examples/: nothing comes from outside the machine.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))  # the benchmarks import each other
sys.path.insert(0, str(REPO / "src"))  # runs from a checkout without an install, as on a borrowed GPU machine
from selection_latency import QUESTIONS  # noqa: E402

PROBABILITY_TOL = 1e-2  # the tiny BLIP-2's fp16-vision probabilities move by up to 2.2e-3 on the CPU
SCORE_TOL = 5e-2        # and its logit differences by up to 8.8e-3 (TF32 on a GPU adds its own)
MEMORY_TOL = 1e-4       # relative to the largest value of each stored feature
PROJECTION_P99, PROJECTION_MAX = 1, 8
# selection_latency's five questions and five more: each question whose top-5 is separated checks one ranking
CHECK_QUESTIONS = (*QUESTIONS, "is the door open", "what is on the wall", "where is the lamp", "is there a window",
                   "what color is the floor")
FAULT_ENV = "OMNIEQA_BENCH_GPU_FAULT"  # names a check whose device result is moved by FAULT_DELTA (tests)
FAULT_DELTA = 10.0
# The paper's Table S4: seconds per question on four H100s, batch 32 per GPU, everything recomputed per question.
PAPER_S4 = {"decoding": 8.03, "cubemap": 3.95, "preprocessing": 4.98, "relevance": 8.20, "embedding": 0.90,
            "dags": 0.001, "materialisation": 0.60, "selection": 26.67, "answer": 2.72}
PAPER_PAIRS = 441_000  # filtered VQAv2 pairs of one training epoch
MODULES = ("torch", "transformers", "peft", "cv2", "safetensors", "moderngl", "trimesh", "onnxruntime",
           "sentence_transformers", "efficientnet_lite_pytorch")


@dataclass(frozen=True)
class Group:
    """Rows measured by one child process within `cap` seconds; `labels` are its rows, in table order."""

    name: str
    cap: float
    labels: tuple[str, ...]


GROUPS = (
    Group("card", 10, ("card: fp16 matmul", "card: bf16 matmul", "card: TF32 matmul", "card: device copy")),
    Group("setup", 40, ("setup: real-size BLIP-2 written (random weights)",)),
    Group("selection", 85, ("selection: memory built (engine)", "selection: ITM scoring",
                            "selection: ITC + ITM on a shortlist", "selection: DAGS", "selection: materialisation (K=5)",
                            "selection: total per question", "refinement (ours-refine) per question")),
    Group("ingest", 65, ("ingest: pipelined (decode, torch projection, ViT-g)", "ingest: ViT-g encode alone",
                         "ingest: serial (build_memory)")),
    Group("answer", 100, ("answer: prefill, 5 views", "answer: 128 tokens", "answer: decode per token")),
    Group("train", 40, ("train: LoRA step, batch 16", "train: peak GPU memory")),
    Group("render", 35, ("render: omnieqa render scene, 2048x1024", "render: render + resample + PNG per frame")),
    Group("lite", 45, ("lite: ingest on CUDA (torch)", "lite: ONNX Runtime CUDA provider forward")),
)
CHECK_CAP = 60
DEFAULT_BUDGET = 480.0  # 8 minutes on one H100: the checks' and every group's cap fit in it


def row(value: float | None, unit: str, peer: str = "", note: str = "") -> dict:
    return {"value": None if value is None else float(value), "unit": unit, "peer": peer, "note": note}


# ---------------------------------------------------------------------------------------------------- helpers


def sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, device: str = "cpu"):
    """(fn(), wall seconds), the device synchronised before and after."""
    sync(device)
    start = time.perf_counter()
    out = fn()
    sync(device)
    return out, time.perf_counter() - start


def quiet_transformers() -> None:
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    hf_logging.set_verbosity_error()


def nvidia_smi_line() -> str | None:
    """nvidia-smi's line for the first card (name, driver, memory, power limit, SM clock), or None."""
    query = "name,driver_version,memory.total,power.limit,clocks.max.sm,pci.bus_id"
    try:
        out = subprocess.run(["nvidia-smi", f"--query-gpu={query}", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    lines = out.stdout.strip().splitlines()
    return lines[0].strip() if out.returncode == 0 and lines else None


def missing_modules() -> list[str]:
    import importlib.util

    return [m for m in MODULES if importlib.util.find_spec(m) is None]


def fault(name: str, values: np.ndarray) -> np.ndarray:
    """`values` moved by FAULT_DELTA at its first element when FAULT_ENV names this check (to show the stop)."""
    if os.environ.get(FAULT_ENV) != name:
        return values
    moved = np.array(values, dtype=np.float64)
    moved.flat[0] += FAULT_DELTA
    return moved


def sample_episode():
    from omnieqa.episode import load_episode

    return load_episode(REPO / "examples" / "sample_episode")


# ------------------------------------------------------------------------------------------------ correctness


def check_projection(device: str, work: Path) -> dict:
    """The torch projection on `device` against OpenCV's, on the sample episode's frames."""
    from omnieqa.engines.work import decode, project, project_on_device
    from omnieqa.memory import ProjectionSettings

    episode = sample_episode()
    settings = ProjectionSettings("cube", 256).resolved(episode)
    images = [decode(f, settings) for f in episode.frames]
    reference = np.stack([v for image in images for v in project(image, settings)]).astype(np.int64)
    got = fault("projection", np.stack(project_on_device(images, settings, device)).astype(np.int64))
    diff = np.abs(got - reference)
    p99, worst = float(np.percentile(diff, 99)), float(diff.max())
    return {"passed": p99 <= PROJECTION_P99 and worst <= PROJECTION_MAX,
            "difference": f"{worst:g} grey levels at most, 99th percentile {p99:g}, mean {diff.mean():.4f}, "
                          f"{(diff > 0).mean():.3%} of values differ ({len(reference)} faces of 256 px)",
            "tolerance": f"99th percentile <= {PROJECTION_P99}, max <= {PROJECTION_MAX}"}


def tiny_blip2(work: Path) -> Path:
    from omnieqa.testing import make_tiny_blip2

    folder = work / "blip2-tiny"
    return folder if (folder / "config.json").is_file() else make_tiny_blip2(folder)


def check_scores(device: str, work: Path) -> dict:
    """The tiny BLIP-2 with fp16 vision on `device` against fp32 on the CPU, 30 cube faces, CHECK_QUESTIONS."""
    import torch

    from omnieqa.models.blip2 import Blip2Relevance
    from omnieqa.views import candidate_views, materialize

    episode = sample_episode()
    views = materialize(episode, candidate_views(episode), 128)
    folder = str(tiny_blip2(work))
    reference_model = Blip2Relevance(folder, device="cpu", dtype=torch.float32)
    reference = reference_model.score(reference_model.encode(views), CHECK_QUESTIONS)
    model = Blip2Relevance(folder, device=device, dtype=torch.float16)
    got = model.score(model.encode(views), CHECK_QUESTIONS)
    score = fault("scores", got.score)
    d_probability = float(np.abs(got.probability - reference.probability).max())
    d_score = float(np.abs(score - reference.score).max())
    # the ranking by score is the ranking by probability (a sigmoid of it), in the units SCORE_TOL bounds
    ranked = np.sort(reference.score, axis=1)[:, ::-1]
    separated = [q for q in range(len(CHECK_QUESTIONS)) if ranked[q, 4] - ranked[q, 5] > 2 * SCORE_TOL]
    same = [q for q in separated if set(np.argsort(-score[q], kind="stable")[:5]) ==
            set(np.argsort(-reference.score[q], kind="stable")[:5])]
    return {"passed": d_probability <= PROBABILITY_TOL and d_score <= SCORE_TOL and bool(separated)
            and len(same) == len(separated),
            "difference": f"probability {d_probability:.2e}, score {d_score:.2e} at most ({model.dtype} vision, "
                          f"{model.matmul_precision} Q-Former matmuls); the same top-5 for {len(same)} of the "
                          f"{len(separated)} questions whose 5th and 6th lie apart ({len(CHECK_QUESTIONS)} asked)",
            "tolerance": f"probability <= {PROBABILITY_TOL}, score <= {SCORE_TOL}, every separated top-5 equal"}


def check_memory(device: str, work: Path) -> dict:
    """The engine's memory of the fp32 tiny BLIP-2 on `device` against the serial CPU build."""
    import torch

    from omnieqa.engines import plan_memories
    from omnieqa.engines.local import LocalEngine
    from omnieqa.memory import ProjectionSettings, build_memory
    from omnieqa.models.blip2 import Blip2Relevance

    torch.backends.cudnn.allow_tf32 = False  # fp32 against fp32: the patch convolution in TF32 would differ
    episode = sample_episode()
    settings = ProjectionSettings("cube", 64)
    folder = str(tiny_blip2(work))
    cpu = Blip2Relevance(folder, device="cpu", dtype=torch.float32)
    reference = build_memory(episode, cpu, work / "memory-cpu", settings, show_progress=False)
    model = Blip2Relevance(folder, device=device, dtype=torch.float32, matmul_precision="highest")
    LocalEngine(model, batch_frames=8, projection="cpu").encode(
        plan_memories([episode], model, work / "memory-device", [settings.resolved(episode)]))
    got = build_memory(episode, model, work / "memory-device", settings, show_progress=False, must_exist=True)
    ref_features, features = reference.features(), got.features()
    same_layout = (got.view_ids == reference.view_ids and got.frame_hashes == reference.frame_hashes
                   and set(features) == set(ref_features)
                   and all(features[k].dtype == v.dtype and features[k].shape == v.shape
                           for k, v in ref_features.items()))
    worst = {}
    for key, value in ref_features.items():
        moved = fault("memory", features[key].double().numpy()) if key == "vision" else features[key].double().numpy()
        worst[key] = float(np.abs(moved - value.double().numpy()).max() / max(1.0, float(value.abs().max())))
    return {"passed": same_layout and max(worst.values()) <= MEMORY_TOL,
            "difference": ("same views, hashes, keys, dtypes and shapes; " if same_layout else
                           "views, hashes, keys, dtypes or shapes differ; ") +
                          ", ".join(f"{k} {v:.2e}" for k, v in worst.items()) + " of the largest value at most",
            "tolerance": f"<= {MEMORY_TOL} of each feature's largest value"}


CHECKS = (("projection", "torch projection vs NumPy/OpenCV", check_projection),
          ("scores", "BLIP-2 scores, fp16 vision vs fp32 CPU", check_scores),
          ("memory", "ingest memory, fp32 model vs serial CPU", check_memory))


def run_checks(device: str, work: Path) -> list[dict]:
    """The checks in order, stopping at the first that fails."""
    quiet_transformers()
    results = []
    for name, title, check in CHECKS:
        result = {"check": name, "title": title, "device": device, **check(device, work)}
        results.append(result)
        print(f"  {title:44s} {'passed' if result['passed'] else 'FAILED'}: {result['difference']}", flush=True)
        if not result["passed"]:
            break
    return results


# ------------------------------------------------------------------------------------------------------- rows


@dataclass(frozen=True)
class Context:
    """What a row's child process knows: its work folder, device, whether it is a smoke run, the card's rates."""

    work: Path
    device: str
    smoke: bool

    @property
    def card(self) -> dict:
        path = self.work / "card-rates.json"
        return json.loads(path.read_text()) if path.is_file() else {}

    def bound(self, flops: float, rate: str) -> str:
        """Seconds `flops` take at the card's measured `rate` (TFLOP/s), or "" when the card row did not run."""
        tflops = self.card.get(rate)
        return f"{rate} bound {flops / (tflops * 1e12):.3g} s" if tflops else ""

    def blip2(self) -> Path:
        """The BLIP-2 the rows run: the setup row's real-size one, or the tiny one in a smoke run."""
        if self.smoke:
            return tiny_blip2(self.work)
        folder = self.work / "blip2-real"
        if not (folder / "config.json").is_file():
            raise RuntimeError("the real-size BLIP-2 is missing: the setup row did not finish")
        return folder


def card_rows(ctx: Context) -> dict:
    import torch

    from omnieqa.models.blip2 import float32_matmul_precision

    n, copy_bytes = (512, 1 << 24) if ctx.smoke else (8192, 1 << 30)
    rates = {}
    for label, dtype, precision in (("fp16", torch.float16, "highest"), ("bf16", torch.bfloat16, "highest"),
                                    ("TF32", torch.float32, "high")):
        a = torch.randn(n, n, device=ctx.device, dtype=dtype)
        b = torch.randn(n, n, device=ctx.device, dtype=dtype)
        with float32_matmul_precision(precision):
            a @ b
            _, seconds = timed(lambda: [a @ b for _ in range(10)], ctx.device)
        rates[label] = 2 * n ** 3 * 10 / seconds / 1e12
    src = torch.empty(copy_bytes, dtype=torch.uint8, device=ctx.device)
    dst = torch.empty_like(src)
    dst.copy_(src)
    _, seconds = timed(lambda: [dst.copy_(src) for _ in range(10)], ctx.device)
    rates["copy GB/s"] = 2 * copy_bytes * 10 / seconds / 1e9
    if ctx.device.startswith("cuda"):
        rates["memory GiB"] = torch.cuda.get_device_properties(0).total_memory / 2 ** 30
    (ctx.work / "card-rates.json").write_text(json.dumps(rates))
    what = f"{n}x{n} matmuls, measured"
    return {"card: fp16 matmul": row(rates["fp16"], "TFLOP/s", what),
            "card: bf16 matmul": row(rates["bf16"], "TFLOP/s", what),
            "card: TF32 matmul": row(rates["TF32"], "TFLOP/s", what),
            "card: device copy": row(rates["copy GB/s"], "GB/s", f"read + write of {copy_bytes >> 20} MiB")}


def setup_rows(ctx: Context) -> dict:
    import torch

    from omnieqa.testing import make_real_size_blip2

    if ctx.smoke:
        _, seconds = timed(lambda: tiny_blip2(ctx.work))
        return {"setup: real-size BLIP-2 written (random weights)": row(seconds, "s", note="tiny (smoke)")}
    partial = ctx.work / f"blip2-real.{os.getpid()}"
    # fp32, as train_step.py --real writes it: the trainer loads the checkpoint's dtype (BLIP-2 for relevance
    # loads fp32 and casts its vision encoder to fp16 itself)
    with torch.device(ctx.device):  # 1.2 B parameters initialised on the GPU: seconds, not a CPU's minute
        _, seconds = timed(lambda: make_real_size_blip2(partial), ctx.device)
    partial.rename(ctx.work / "blip2-real")  # whole or absent: a cut setup leaves no half-written model
    return {"setup: real-size BLIP-2 written (random weights)": row(seconds, "s", "", "ViT-g/14 364 px, "
                                                                         "Q-Former, random weights")}


def selection_rows(ctx: Context) -> dict:
    import warnings

    from omnieqa.config import load_preset
    from omnieqa.engines import plan_memories
    from omnieqa.engines.local import LocalEngine
    from omnieqa.engines.work import default_batch_frames
    from omnieqa.episode import load_episode
    from omnieqa.models import load_model
    from omnieqa.pipeline import MemoryPool, Pipeline
    from selection_latency import real_size_flops, synthetic_episode

    frames, width = (6, 512) if ctx.smoke else (170, 2048)
    spec = f"blip2:local:{ctx.blip2()}"
    model = load_model(spec, device=ctx.device)
    episode = load_episode(synthetic_episode(ctx.work / "selection-episode", frames, width))
    pool, cache = MemoryPool(), ctx.work / "selection-cache"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "ours" is fine-tuned in the paper; random weights have no adapter
        ours, refine = (Pipeline(load_preset(name).override(model=spec), model=model, cache_dir=cache,
                                 show_progress=False, memories=pool) for name in ("ours", "ours-refine"))
        shortlist = 16 if ctx.smoke else 256
        short = Pipeline(load_preset("ours").override(model=spec, shortlist=shortlist), model=model, cache_dir=cache,
                         show_progress=False, memories=pool)
    engine = LocalEngine(model, batch_frames=default_batch_frames(ctx.device))
    report = engine.encode(plan_memories([episode], model, cache, [ours.settings(episode)]))
    n = len(ours.memory(episode).views)

    def ask(pipeline, question: str) -> dict:
        result = pipeline.select_many(episode, [question])[0]
        pipeline.materialize(episode, result)
        return {**result.seconds, "probed": result.refined.probed if result.refined else 0}

    ask(ours, QUESTIONS[0])  # warm: the memory read from disk and placed on the device once
    asked = [ask(ours, q) for q in QUESTIONS]
    ask(refine, QUESTIONS[0])
    refined = [ask(refine, q) for q in QUESTIONS[1:]]
    ask(short, QUESTIONS[0])  # its first question derives the ITC image features once
    shortlisted = [ask(short, q) for q in QUESTIONS]

    def median(rows, key):
        return statistics.median(r[key] for r in rows)

    scoring, dags, materialise = (median(asked, k) for k in ("scoring", "selection", "materialization"))
    total = scoring + dags + materialise
    pair_bound = ""
    if not ctx.smoke:
        _, pair_gflop = real_size_flops()
        pair_bound = ctx.bound(n * pair_gflop * 1e9, "TF32")
        pair_bound = f"; {pair_bound}" if pair_bound else ""
    s4 = "paper Table S4 (4 H100)"
    return {
        "selection: memory built (engine)": row(
            report.frames_per_second, "frames/s", f"{s4} redoes per question: decoding {PAPER_S4['decoding']} + "
            f"cubemap {PAPER_S4['cubemap']} + preprocessing {PAPER_S4['preprocessing']} + embedding "
            f"{PAPER_S4['embedding']} s", f"once per episode: {n} views, {report.frames} frames"),
        "selection: ITM scoring": row(scoring, "s", f"{s4} relevance estimation {PAPER_S4['relevance']} s"
                                      f"{pair_bound}", f"{n} views, {model.matmul_precision} matmuls"),
        "selection: ITC + ITM on a shortlist": row(
            median(shortlisted, "scoring"), "s", f"ITM on all {n} views {scoring:.3g} s",
            f"shortlist={shortlist}: ITC ranks all {n}, ITM on {min(shortlist, n)}"),
        "selection: DAGS": row(dags, "s", f"{s4} {PAPER_S4['dags']} s"),
        "selection: materialisation (K=5)": row(materialise, "s", f"{s4} {PAPER_S4['materialisation']} s"),
        "selection: total per question": row(total, "s", f"{s4} total selection {PAPER_S4['selection']} s",
                                             f"{PAPER_S4['selection'] / total:.0f}x faster" if total else ""),
        "refinement (ours-refine) per question": row(
            median(refined, "refinement"), "s", f"ours per question {total:.3g} s on the same memory",
            f"{median(refined, 'probed'):.0f} views probed"),
    }


def ingest_rows(ctx: Context) -> dict:
    from ingest import measure
    from selection_latency import real_size_flops, synthetic_episode

    frames, width = (8, 512) if ctx.smoke else (96, 2048)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 2
    episode = synthetic_episode(ctx.work / "ingest-episode", frames, width)
    rates = measure(f"blip2:local:{ctx.blip2()}", episode, width // 4, ctx.device, cores, 16 if not ctx.smoke else 4, 1)
    bound = ""
    if not ctx.smoke:
        vision_gflop, _ = real_size_flops()
        seconds = ctx.bound(6 * vision_gflop * 1e9, "fp16")
        bound = f"; {seconds} per frame" if seconds else ""
    ratio = rates["pipeline"] / rates["encode"]
    return {"ingest: pipelined (decode, torch projection, ViT-g)": row(
                rates["pipeline"], "frames/s", f"encode alone: ratio {ratio:.2f}x (goal >= 0.9)",
                f"{frames} frames of {width} px, {cores} decode threads"),
            "ingest: ViT-g encode alone": row(rates["encode"], "frames/s", f"6 views a frame{bound}"),
            "ingest: serial (build_memory)": row(rates["serial"], "frames/s",
                                                 f"pipelined {rates['pipeline'] / rates['serial']:.2f}x serial")}


def answer_rows(ctx: Context) -> dict:
    import torch

    from answer_latency import measure, qwen2_vl_folder
    from omnieqa.answer import load_answerer
    from omnieqa.testing import make_tiny_qwen_vl

    folder = ctx.work / "qwen2-vl"
    (_, build_s) = timed(lambda: make_tiny_qwen_vl(folder) if ctx.smoke else
                         qwen2_vl_folder(folder, "7b", ctx.device), ctx.device)
    if ctx.device.startswith("cuda"):
        torch.cuda.empty_cache()
    answerer, load_s = timed(lambda: load_answerer(f"hf:local:{folder}", device=ctx.device), ctx.device)
    shutil.rmtree(folder)  # 16 GB of the 7B's weights, loaded: the disk of a borrowed machine is not large
    m = measure(answerer, 5, 512, 128, runs=1 if ctx.smoke else 3)
    weights = sum(p.numel() * p.element_size() for p in answerer.model.parameters())
    parameters = sum(p.numel() for p in answerer.model.parameters())
    more = max(1, m["decoded"] - 1)
    per_token = (m["answer_s"] - m["prefill_s"]) / more
    bandwidth = ctx.card.get("copy GB/s")
    floor = f"weights / copy bandwidth {weights / (bandwidth * 1e9) * 1e3:.2f} ms" if bandwidth else ""
    arch = "tiny Qwen2-VL (smoke)" if ctx.smoke else "Qwen2-VL-7B architecture"
    return {"answer: prefill, 5 views": row(m["prefill_s"], "s", ctx.bound(2 * parameters * m["prompt_tokens"], "bf16"),
                                            f"{m['visual_tokens']} visual of {m['prompt_tokens']} tokens; {arch}, "
                                            f"{answerer.dtype}, {weights / 1e9:.1f} GB"),
            "answer: 128 tokens": row(m["answer_s"], "s", f"paper {PAPER_S4['answer']} s (Qwen2-VL-72B, 4 H100)",
                                      f"{m['decoded']} decoded; built {build_s:.0f} s, loaded {load_s:.0f} s"),
            "answer: decode per token": row(per_token * 1e3, "ms", floor)}


def train_rows(ctx: Context) -> dict:
    from omnieqa.testing import make_vqav2
    from omnieqa.training.trainer import Example
    from omnieqa.training.vqav2 import load_pairs
    from train_step import step_seconds

    steps = 2 if ctx.smoke else 3
    data = make_vqav2(ctx.work / "vqa", n_images=16 * (steps + 2))
    examples = [Example(p.image, p.question) for p in load_pairs(data)]
    per_step, peak = step_seconds(ctx.blip2(), examples, ctx.work / "train-out", ctx.device, 64, steps)
    card = ctx.card.get("memory GiB")
    return {"train: LoRA step, batch 16": row(per_step, "s", f"one epoch of {PAPER_PAIRS} pairs: "
                                              f"{PAPER_PAIRS / 16 * per_step / 3600:.1f} h",
                                              f"mean of {steps} steps after a warm-up one"),
            "train: peak GPU memory": row(None if peak != peak else peak, "GiB",
                                          f"of the card's {card:.0f} GiB" if card else "")}


def render_rows(ctx: Context) -> dict:
    from omnieqa.render.errors import RenderError
    from omnieqa.render.synthetic import box_room
    from render import frame_seconds

    width = 512 if ctx.smoke else 2048
    scene = ctx.work / "room.glb"
    if ctx.smoke:
        box_room(scene, subdivisions=4, texture_size=64, clutter=3)
    gpu = ctx.device.startswith("cuda")
    labels = GROUPS[[g.name for g in GROUPS].index("render")].labels
    try:
        seconds, _ = frame_seconds(scene, 2 if ctx.smoke else 5, width, gpu, report=lambda m: print(m, flush=True))
    except RenderError as exc:
        return {label: {**row(None, "", note=str(exc)), "status": f"no NVIDIA EGL: {exc}"} for label in labels}
    per_frame = seconds["render"] + seconds["resample"] + seconds["png"]
    poses = ctx.work / "poses"
    poses.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    n = 4 if ctx.smoke else 10
    for k in range(n):
        pose = np.eye(4)
        pose[:3, 3] = rng.uniform([-2, 1.2, -2], [2, 1.8, 2])
        np.savetxt(poses / f"{k:05d}.txt", pose, fmt="%.6f")
    omnieqa = [sys.executable, "-c", "import sys; from omnieqa.cli import main; sys.exit(main())"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")])}
    cmd = omnieqa + ["render", "scene", str(scene), "--poses", str(poses), "--out", str(ctx.work / "rendered"),
                     "--width", str(width), "-q"] + (["--gpu"] if gpu else [])
    _, wall = timed(lambda: subprocess.run(cmd, check=True, env=env, capture_output=True))
    return {labels[0]: row(n / wall, "frames/s", "llvmpipe goal: 1.5 s a frame on 2 CPU cores",
                           f"{n} frames, start-up and scene load included; {seconds['renderer']}"),
            labels[1]: row(per_frame, "s", f"render {seconds['render']:.3f} + resample {seconds['resample']:.3f} + "
                                           f"PNG {seconds['png']:.3f} s", f"{seconds['triangles']} triangles")}


def lite_rows(ctx: Context) -> dict:
    import torch

    from lite_speed import make_episode
    from omnieqa.episode import load_episode
    from omnieqa.memory import ProjectionSettings, build_memory
    from omnieqa.models.lite import LiteRelevance
    from omnieqa.models.lite_vision import HEAD
    from omnieqa.onnx_cpu import import_onnxruntime

    cache = ctx.work / "lite-cache"
    os.environ["OMNIEQA_CACHE"] = str(cache)
    episode = load_episode(make_episode(ctx.work / "lite-episode", 4 if ctx.smoke else 24))
    views = 6 * len(episode)
    rates = {}
    for device in dict.fromkeys((ctx.device, "cpu")):
        model = LiteRelevance(device=device, cache_dir=cache)
        model.encode([np.zeros((64, 64, 3), np.uint8)])  # the ONNX export and kernels, before any timing
        _, seconds = timed(lambda: build_memory(episode, model, cache / f"memory-{device}", ProjectionSettings(),
                                                show_progress=False), device)
        rates[device] = (views / seconds, type(model.vision).__name__, model.input_size)
    out = {"lite: ingest on CUDA (torch)": row(rates[ctx.device][0], "views/s",
                                               f"CPU ({rates['cpu'][1]}, {torch.get_num_threads()} threads) "
                                               f"{rates['cpu'][0]:.1f} views/s", f"{views} cube faces")}
    label = "lite: ONNX Runtime CUDA provider forward"
    try:
        ort = import_onnxruntime()
    except ImportError:
        out[label] = {**row(None, ""), "status": "skipped: onnxruntime not installed"}
        return out
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        out[label] = {**row(None, "", note="install onnxruntime-gpu for it"),
                      "status": "skipped: onnxruntime has no CUDA provider"}
        return out
    size = rates["cpu"][2]
    fp32 = next((cache / "lite").glob(f"*-{size}px-{HEAD}.onnx"))
    session = ort.InferenceSession(str(fp32), providers=["CUDAExecutionProvider"])
    pixels = np.random.default_rng(0).normal(size=(8, 3, size, size)).astype(np.float32)
    session.run(None, {"pixels": pixels})
    _, seconds = timed(lambda: [session.run(None, {"pixels": pixels}) for _ in range(10)])
    out[label] = row(seconds / 80 * 1e3, "ms/view", "", f"fp32 export at {size} px, batch 8, "
                                                        f"providers {session.get_providers()[0]}")
    return out


ROW_FUNCTIONS = {"card": card_rows, "setup": setup_rows, "selection": selection_rows, "ingest": ingest_rows,
                 "answer": answer_rows, "train": train_rows, "render": render_rows, "lite": lite_rows}


# ------------------------------------------------------------------------------------------------------ parent


def child(what: str, work: Path, device: str, smoke: bool) -> int:
    """In a child process: run the checks or one group's rows and write them as JSON to work/<what>.json."""
    out = work / f"{what}.json"
    if what == "check":
        results = run_checks(device, work)
        out.write_text(json.dumps(results))
        return 0 if all(r["passed"] for r in results) else 1
    quiet_transformers()
    rows = ROW_FUNCTIONS[what](Context(work, device, smoke))
    out.write_text(json.dumps(rows))
    return 0


def run_child(what: str, cap: float, work: Path, device: str, smoke: bool) -> tuple[str, float]:
    """Run a child within `cap` seconds, its output kept in work/<what>.log: ("ok" | "cut" | "failed", seconds)."""
    cmd = [sys.executable, __file__, "--child", what, "--work", str(work), "--device", device] + \
        ["--smoke"] * smoke
    start = time.perf_counter()
    with open(work / f"{what}.log", "w") as log:
        # its own process group, so that a row cut at its cap takes its helpers (decode threads' processes,
        # the render CLI) with it
        process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            code = process.wait(timeout=cap)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            return "cut", time.perf_counter() - start
    return ("ok" if code == 0 else "failed"), time.perf_counter() - start


def log_tail(work: Path, what: str, lines: int = 12) -> str:
    path = work / f"{what}.log"
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.is_file() else ""


def group_rows(group: Group, work: Path, status: str, seconds: float) -> list[dict]:
    """The group's rows for the table: measured ones from its JSON, the others with the group's status."""
    measured = {}
    if status == "ok":
        measured = json.loads((work / f"{group.name}.json").read_text())
    rows = []
    for label in group.labels:
        if label in measured:
            rows.append({"group": group.name, "row": label, "status": measured[label].pop("status", "ok"),
                         **measured[label]})
        else:
            rows.append({"group": group.name, "row": label, "status": status, **row(None, "")})
    for r in rows:
        r["group_seconds"] = round(seconds, 1)
    return rows


def format_value(r: dict) -> str:
    if r["status"] != "ok":
        return r["status"]
    value = r["value"]
    return f"{value:.4g} {r['unit']}" if value is not None else "-"


def print_table(rows: list[dict]) -> None:
    print(f"\n{'row':52s} {'ours':>22s}   peer / limit")
    for r in rows:
        value = format_value(r)
        peer = "; ".join(p for p in (r["peer"], r["note"]) if p)
        if len(value) > 22:  # a status: on its own, the peer after it
            print(f"{r['row']:52s} {value}" + (f"   {peer}" if peer else ""))
        else:
            print(f"{r['row']:52s} {value:>22s}   {peer}")


def environment() -> dict:
    import torch

    cuda = torch.cuda.is_available()
    return {"python": sys.version.split()[0], "torch": torch.__version__, "torch_cuda": torch.version.cuda,
            "cuda_available": cuda, "device_name": torch.cuda.get_device_name(0) if cuda else None,
            "device_count": torch.cuda.device_count() if cuda else 0, "nvidia_smi": nvidia_smi_line(),
            "missing_modules": missing_modules()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "bench-gpu.json", help="the table as JSON")
    parser.add_argument("--budget", type=float, default=DEFAULT_BUDGET,
                        help="seconds for the whole run (the caps shrink to what is left)")
    parser.add_argument("--smoke", action="store_true", help="the rows with the tiny models on this machine")
    parser.add_argument("--cap-scale", type=float, default=1.0,
                        help="multiply every cap (they are sized for one H100; a CPU smoke run needs more)")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder [default: a temporary one]")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--device", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return child(args.child, args.work, args.device, args.smoke)

    start = time.perf_counter()
    os.environ["HF_HUB_OFFLINE"] = "1"  # the children load only what this script wrote; no hub is asked
    env = environment()
    cuda = env["cuda_available"]
    device = "cuda" if cuda else "cpu"
    print(f"torch {env['torch']} (CUDA build {env['torch_cuda']}); torch.cuda.is_available(): {cuda}"
          + (f"; {env['device_count']} x {env['device_name']}" if cuda else ""))
    print(f"nvidia-smi: {env['nvidia_smi'] or 'not found'}")
    if env["missing_modules"]:
        print(f"missing modules (the rows needing them fail): {', '.join(env['missing_modules'])}")
    report = {"started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "command": " ".join([Path(sys.executable).name, *sys.argv]), "budget_s": args.budget,
              "smoke": args.smoke, **env, "correctness": [], "rows": []}
    with tempfile.TemporaryDirectory(prefix="bench-gpu-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        print(f"\ncorrectness on the tiny models, {device} against the CPU reference"
              + ("" if cuda else " (no CUDA: CPU fallbacks)"), flush=True)
        status, seconds = run_child("check", min(CHECK_CAP * args.cap_scale, args.budget), work, device, False)
        checks = json.loads((work / "check.json").read_text()) if (work / "check.json").is_file() else []
        report["correctness"] = checks
        print(log_tail(work, "check", 40))
        if status != "ok" or not checks or not all(c["passed"] for c in checks):
            why = f"cut at {seconds:.0f} s" if status == "cut" else "a CUDA path differs from its CPU reference"
            print(f"\ncorrectness failed ({why}): stopping before any measurement")
            write_report(args.out, report, start)
            return 1
        deadline = start + args.budget
        failed = False
        for group in GROUPS:
            if not (cuda or args.smoke):
                report["rows"] += group_rows(group, work, "skipped: no CUDA", 0.0)
                continue
            cap = min(group.cap * args.cap_scale, deadline - time.perf_counter())
            if cap < 1:
                report["rows"] += group_rows(group, work, f"cut at 0 s (the {args.budget:.0f} s budget is spent)", 0)
                continue
            print(f"{group.name} (cap {cap:.0f} s) ...", flush=True)
            status, seconds = run_child(group.name, cap, work, device, args.smoke)
            if status == "cut":
                status = f"cut at {cap:.0f} s"
            elif status == "failed":
                failed = True
                tail = log_tail(work, group.name)
                print(tail)
                status = "failed: " + (tail.splitlines()[-1] if tail else "no output")
            report["rows"] += group_rows(group, work, status, seconds)
    print_table(report["rows"])
    write_report(args.out, report, start)
    return 1 if failed else 0


def write_report(path: Path, report: dict, start: float) -> None:
    report["wall_s"] = round(time.perf_counter() - start, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    print(f"\n{report['wall_s']:.0f} s in all; written to {path}")


if __name__ == "__main__":
    sys.exit(main())
