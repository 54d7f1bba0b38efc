"""`omnieqa serve` under load, against the CLI's one process per question, on this machine (127.0.0.1 only).

    python benchmarks/serve.py                    # lite (the offline default), 170 frames of 512x256
    python benchmarks/serve.py --model tiny       # the test suite's tiny BLIP-2

Sections:
1. streaming a 170-frame episode in (JPEG uploads): frames per second acknowledged (on disk), and the time until
   all of them are encoded;
2. question latency (POST /select) with that warm memory, p50 and p95, against `omnieqa select --json` as a
   fresh process per question over the same frames and the same, already built, memory; their ratio (goal >= 10x);
3. frames per second accepted into a second episode while a client asks questions about the first without pause,
   and the latency of those questions until the second episode is encoded (the encoder busy meanwhile);
4. a load test: `--load` requests (uploads to two episodes and questions, 4 clients), bounded in time: errors,
   and whether every acknowledged frame is stored and encoded.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from selection_latency import QUESTIONS, synthetic_episode  # noqa: E402


def percentiles(seconds: list[float]) -> str:
    ms = np.array(seconds) * 1000
    return f"p50 {np.percentile(ms, 50):8.1f} ms   p95 {np.percentile(ms, 95):8.1f} ms   (n={len(ms)})"


def post_frame(client, episode: str, path: Path) -> dict:
    reply = client.post(f"/episodes/{episode}/frames", files={"image": (path.name, path.read_bytes(), "image/jpeg")})
    reply.raise_for_status()
    return reply.json()


def ask(client, episode: str, question: str) -> tuple[float, dict]:
    start = time.perf_counter()
    reply = client.post(f"/episodes/{episode}/select", json={"question": question})
    reply.raise_for_status()
    return time.perf_counter() - start, reply.json()


def wait_encoded(client, episode: str, n: int, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        summary = client.get(f"/episodes/{episode}").json()
        if summary["frames_encoded"] >= n or summary["error"]:
            return summary
        time.sleep(0.1)
    raise TimeoutError(f"{episode}: not encoded within {timeout:.0f} s: {summary}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="lite", help="lite, tiny (the tests' tiny BLIP-2) or any model spec")
    parser.add_argument("--frames", type=int, default=170)
    parser.add_argument("--width", type=int, default=512, help="frame width in px (height = width / 2)")
    parser.add_argument("--questions", type=int, default=30)
    parser.add_argument("--cli-runs", type=int, default=3)
    parser.add_argument("--stream", type=int, default=60, help="frames streamed while questions run")
    parser.add_argument("--load", type=int, default=300, help="requests in the load test")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds any one phase may take")
    args = parser.parse_args()

    import httpx

    from omnieqa.service.local import LocalServer

    tmp = Path(tempfile.mkdtemp(prefix="omnieqa-serve-bench-"))
    spec = args.model
    if spec == "tiny":
        from omnieqa.testing import make_tiny_blip2

        spec = f"blip2:local:{make_tiny_blip2(tmp / 'tiny_blip2')}"
    frames = sorted(synthetic_episode(tmp / "frames", args.frames + args.stream + args.load, args.width).iterdir())
    warm, streamed, load = (frames[:args.frames], frames[args.frames:args.frames + args.stream],
                            frames[args.frames + args.stream:])
    cache = tmp / "cache"
    print(f"omnieqa serve benchmark: model {args.model}, {args.width}x{args.width // 2} JPEG frames, CPU, "
          f"server on 127.0.0.1")
    start = time.perf_counter()
    server = LocalServer("--model", spec, "--cache", str(cache)).wait_ready(args.timeout)
    print(f"   server ready in {time.perf_counter() - start:.1f} s (model loaded once)")
    try:
        with httpx.Client(base_url=server.url, timeout=args.timeout) as client:
            start = time.perf_counter()
            for path in warm:
                post_frame(client, "warm", path)
            accepted = time.perf_counter() - start
            wait_encoded(client, "warm", len(warm), args.timeout)
            encoded = time.perf_counter() - start
            print(f"\n1. {len(warm)} frames streamed in: {len(warm) / accepted:.1f} frames/s acknowledged; all "
                  f"encoded after {encoded:.1f} s ({len(warm) / encoded:.2f} frames/s)")

            ask(client, "warm", QUESTIONS[0])
            latencies = [ask(client, "warm", QUESTIONS[i % len(QUESTIONS)])[0] for i in range(args.questions)]
            folder = cache / "service" / "episodes" / "warm"
            cli = []
            for i in range(args.cli_runs):
                start = time.perf_counter()
                subprocess.run([str(Path(sys.executable).with_name("omnieqa")), "select", str(folder),
                                QUESTIONS[i % len(QUESTIONS)], "--model", spec, "--cache", str(cache), "--json",
                                "-q"], check=True, capture_output=True, timeout=args.timeout)
                cli.append(time.perf_counter() - start)
            print(f"\n2. question latency, warm memory of {len(warm)} frames ({6 * len(warm)} candidate views)")
            print(f"   omnieqa serve  POST /select          {percentiles(latencies)}")
            print(f"   omnieqa select (a process each)      {percentiles(cli)}")
            print(f"   ratio (CLI median / serve median)    {statistics.median(cli) / statistics.median(latencies):8.1f} x"
                  "   (goal >= 10 x)")

            stop = threading.Event()
            during: list[float] = []

            def keep_asking():
                with httpx.Client(base_url=server.url, timeout=args.timeout) as asker:
                    while not stop.is_set():
                        during.append(ask(asker, "warm", QUESTIONS[len(during) % len(QUESTIONS)])[0])

            asker = threading.Thread(target=keep_asking)
            asker.start()
            start = time.perf_counter()
            for path in streamed:
                post_frame(client, "second", path)
            accepted = time.perf_counter() - start
            wait_encoded(client, "second", len(streamed), args.timeout)
            stop.set()
            asker.join()
            print(f"\n3. {len(streamed)} frames into a second episode while questions run: "
                  f"{len(streamed) / accepted:.1f} frames/s acknowledged")
            print(f"   questions until they are encoded     {percentiles(during)}")

            load_test(server.url, load, args)
    finally:
        server.kill()


def load_test(url: str, frames: list[Path], args) -> None:
    import httpx

    n_questions = args.load // 3
    uploads = frames[:args.load - n_questions]
    jobs = [("upload", f"load-{i % 2}", path) for i, path in enumerate(uploads)] + \
           [("select", "warm", QUESTIONS[i % len(QUESTIONS)]) for i in range(n_questions)]
    rng = np.random.default_rng(0)
    jobs = [jobs[i] for i in rng.permutation(len(jobs))]
    acked: dict[str, list[int]] = {"load-0": [], "load-1": []}
    errors: list[str] = []
    lock = threading.Lock()
    local = threading.local()

    def run(job):
        if not hasattr(local, "client"):
            local.client = httpx.Client(base_url=url, timeout=120)
        kind, episode, what = job
        try:
            if kind == "upload":
                index = post_frame(local.client, episode, what)["index"]
                with lock:
                    acked[episode].append(index)
            else:
                ask(local.client, episode, what)
        except (httpx.HTTPError, KeyError) as exc:
            with lock:
                errors.append(f"{kind} {episode}: {exc}")

    start = time.perf_counter()
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(run, jobs, timeout=args.timeout))
    seconds = time.perf_counter() - start
    with httpx.Client(base_url=url, timeout=120) as client:
        summaries = {e: wait_encoded(client, e, len(acked[e]), args.timeout) for e in acked}
    lost = sum(len(acked[e]) - summaries[e]["frames_encoded"] for e in acked)
    contiguous = all(sorted(acked[e]) == list(range(len(acked[e]))) for e in acked)
    print(f"\n4. load test: {len(jobs)} requests ({len(uploads)} uploads to 2 episodes, {n_questions} questions), "
          f"4 clients, {seconds:.1f} s: {len(errors)} errors; {sum(map(len, acked.values()))} frames acknowledged, "
          f"{sum(s['frames_encoded'] for s in summaries.values())} encoded, {lost} lost; indices contiguous: "
          f"{contiguous}")
    for message in errors[:5]:
        print(f"   {message}")


if __name__ == "__main__":
    main()
