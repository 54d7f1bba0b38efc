from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# The default cache (where checkpoint hash records go) lives outside the user's home during tests.
os.environ.setdefault("OMNIEQA_CACHE", tempfile.mkdtemp(prefix="omnieqa-tests-"))
# torch's OpenMP threads spin after each parallel region (libgomp's default): where more threads want the 2 cores
# than there are (the Ray tests' actors beside the driver, any other process), the spinning ones take the cores
# from those that work, and the tiny-BLIP-2 training steps ran 70 times slower (637 s instead of 9). Waiting
# passively keeps the thread count, so every result is the default's. libgomp reads this as torch loads it, so it
# is set here, before any test module imports torch; subprocesses and Ray's workers inherit it.
os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

REPO = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
SAMPLE_EPISODE = REPO / "examples" / "sample_episode"
SHARED_PANORAMAS = REPO.parent / "shared" / "data" / "panoramas"
_SYNTHETIC = ("pytorch360convert_basic", "py360convert_assets_demo")


def real_photo_panoramas():
    """pytest params: the real photo panoramas of ../shared at their original size (CI and developers have
    ../shared beside the clone; without it these cases are skipped, and the sample episode's copies still run
    the other tests)."""
    if SHARED_PANORAMAS.is_dir():
        found = sorted(p for p in SHARED_PANORAMAS.iterdir()
                       if p.suffix in (".png", ".jpg") and not p.name.startswith(_SYNTHETIC))
        if found:
            return [pytest.param(p, id=p.name) for p in found]
    return [pytest.param(None, marks=pytest.mark.skip(reason=f"{SHARED_PANORAMAS} not found"), id="no-shared")]


def sample_photo(name: str = "01_bedroom.jpg") -> Path:
    return SAMPLE_EPISODE / name


@pytest.fixture(scope="session")
def labelled_panorama() -> np.ndarray:
    from omnieqa.images import read_image

    return read_image(DATA / "labelled_faces_2048x1024.png")


@pytest.fixture(scope="session")
def sample_episode_dir() -> Path:
    return SAMPLE_EPISODE


@pytest.fixture(scope="session")
def tiny_blip2(tmp_path_factory) -> Path:
    from omnieqa.testing import make_tiny_blip2

    return make_tiny_blip2(tmp_path_factory.mktemp("tiny_blip2"))


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory) -> Path:
    from omnieqa.testing import make_tiny_clip

    return make_tiny_clip(tmp_path_factory.mktemp("tiny_clip"))


@pytest.fixture(scope="session")
def tiny_siglip(tmp_path_factory) -> Path:
    from omnieqa.testing import make_tiny_siglip

    return make_tiny_siglip(tmp_path_factory.mktemp("tiny_siglip"))


@pytest.fixture(scope="session", params=["2", "2.5"], ids=["qwen2-vl", "qwen2.5-vl"])
def tiny_qwen(request, tmp_path_factory) -> Path:
    from omnieqa.testing import make_tiny_qwen_vl

    return make_tiny_qwen_vl(tmp_path_factory.mktemp(f"tiny_qwen{request.param}"), request.param)


@pytest.fixture(scope="session")
def seed_lite():
    """seed(cache, labels=True): put lite's ONNX exports (and, with labels, its class-name embeddings) into
    `cache`/lite as hard links to the session cache's, which are made once, so a CLI test that gives --cache (which
    holds everything lite writes) does not export them again: minutes on a loaded 2-core machine."""
    from omnieqa.models import load_model

    load_model("lite", device="cpu").vision  # the session cache's exports and label embeddings
    made = Path(os.environ["OMNIEQA_CACHE"]) / "lite"

    def seed(cache: Path, labels: bool = True) -> Path:
        folder = Path(cache) / "lite"
        folder.mkdir(parents=True, exist_ok=True)
        for path in made.iterdir():
            if path.suffix == ".onnx" or (labels and path.suffix == ".npy"):
                os.link(path, folder / path.name)
        return Path(cache)

    return seed


class CountingModel:
    """Wraps a relevance model, counting encoded views; can fail after a number of views (a killed build)."""

    def __init__(self, model, fail_after: int | None = None):
        self.inner, self.fail_after, self.encoded = model, fail_after, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def encode(self, views):
        if self.fail_after is not None and self.encoded + len(views) > self.fail_after:
            raise KeyboardInterrupt("simulated kill")
        self.encoded += len(views)
        return self.inner.encode(views)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (`make test`), the tests that use the session's Ray cluster run on one worker
    (`--dist loadgroup`): spread over two, each worker started a cluster of its own on the same cores."""
    for item in items:
        if "ray_cluster" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("ray"))
