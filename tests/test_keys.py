"""Every cache key derives from one model description: each input that changes features changes the memory key,
what changes only scores changes the score key, an unchanged setup keeps both; hub ids fail fast offline."""

from __future__ import annotations

import json
import os
import shutil
import socket

import pytest
import torch

from omnieqa.episode import load_episode
from omnieqa.memory import ProjectionSettings, build_memory, settings_key
from omnieqa.models import load_model
from omnieqa.models.hub import ModelLoadError
from omnieqa.models.spec import SpecError

SMALL = ProjectionSettings("cube", 32, "bilinear")


def _key(model) -> str:
    return settings_key(model, SMALL, "all")


@pytest.fixture(scope="module")
def base_key(tiny_blip2):
    return _key(load_model(f"blip2:local:{tiny_blip2}", device="cpu"))


@pytest.fixture
def folder_copy(tiny_blip2, tmp_path):
    return shutil.copytree(tiny_blip2, tmp_path / "copy")


def test_unchanged_setup_keeps_the_key_wherever_the_folder_is(tiny_blip2, folder_copy, base_key):
    assert _key(load_model(f"blip2:local:{tiny_blip2}", device="cpu")) == base_key
    assert _key(load_model(f"blip2:local:{folder_copy}", device="cpu")) == base_key, "content, not the folder's path"


def _edit_json(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize("change", ["tokenizer file", "preprocessor config", "weights"])
def test_each_checkpoint_file_is_in_the_key(folder_copy, base_key, change):
    if change == "tokenizer file":
        _edit_json(folder_copy / "tokenizer_config.json", lambda d: d.update(model_max_length=48))
    elif change == "preprocessor config":
        _edit_json(folder_copy / "preprocessor_config.json", lambda d: d.update(image_mean=[0.5, 0.5, 0.5]))
    else:
        from safetensors.torch import load_file, save_file

        weights = load_file(folder_copy / "model.safetensors")
        weights["itm_head.bias"] = weights["itm_head.bias"] + 1.0  # same size, other bytes
        save_file(weights, folder_copy / "model.safetensors", metadata={"format": "pt"})
    assert _key(load_model(f"blip2:local:{folder_copy}", device="cpu")) != base_key


def test_dtype_device_and_feature_format_are_in_the_key(tiny_blip2, base_key, monkeypatch):
    from omnieqa.models import blip2

    half = load_model(f"blip2:local:{tiny_blip2}", device="cpu", dtype=torch.float16)
    assert _key(half) != base_key
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    model.device = torch.device("cuda", 0)  # what a memory encoded on a GPU records
    gpu_key = _key(model)
    model.device = torch.device("cuda", 1)
    assert gpu_key != base_key and _key(model) == gpu_key, "the device type counts, not which GPU"
    monkeypatch.setattr(blip2, "FEATURE_FORMAT", blip2.FEATURE_FORMAT + 1)
    assert _key(load_model(f"blip2:local:{tiny_blip2}", device="cpu")) != base_key


def test_scoring_precision_keys_scores_not_the_memory(tiny_blip2, sample_episode_dir, tmp_path):
    episode = load_episode(sample_episode_dir)
    exact = build_memory(episode, load_model(f"blip2:local:{tiny_blip2}", device="cpu"), tmp_path, SMALL,
                         show_progress=False)
    tf32 = build_memory(episode, load_model(f"blip2:local:{tiny_blip2}", device="cpu", matmul_precision="high"), tmp_path,
                        SMALL, show_progress=False)
    assert exact.key == tf32.key and exact.score_key() != tf32.score_key()


def test_clip_key_has_dtype_and_tokenizer(tiny_clip, tmp_path):
    base = _key(load_model(f"clip:local:{tiny_clip}", device="cpu"))
    assert _key(load_model(f"clip:local:{tiny_clip}", device="cpu", dtype=torch.float16)) != base
    copy = shutil.copytree(tiny_clip, tmp_path / "clip")
    _edit_json(copy / "tokenizer.json", lambda d: d["model"]["vocab"].update({"zzz</w>": len(d["model"]["vocab"])}))
    assert _key(load_model(f"clip:local:{copy}", device="cpu")) != base


def test_caption_key_has_the_answerers_endpoint_and_model():
    a = load_model("caption:openai:captioner", base_url="http://127.0.0.1:9/v1")
    b = load_model("caption:openai:captioner", base_url="http://127.0.0.1:10/v1")
    c = load_model("caption:openai:other", base_url="http://127.0.0.1:9/v1")
    again = load_model("caption:openai:captioner", base_url="http://127.0.0.1:9/v1")
    assert len({_key(a), _key(b), _key(c)}) == 3 and _key(again) == _key(a)


def _fake_hub_cache(root, repo_id, snapshots, ref=None):
    repo = root / f"models--{repo_id.replace('/', '--')}"
    for commit in snapshots:
        (repo / "snapshots" / commit).mkdir(parents=True)
        (repo / "snapshots" / commit / "config.json").write_text("{}")
    if ref:
        (repo / "refs").mkdir()
        (repo / "refs" / "main").write_text(ref)
    return root


@pytest.mark.parametrize("case", ["ref", "one snapshot", "two snapshots, no ref", "nothing cached"])
def test_hub_commit_is_resolved_or_refused(tmp_path, monkeypatch, case):
    from huggingface_hub import constants

    from omnieqa.models.hub import checkpoint_identity

    a, b = "a" * 40, "b" * 40
    layout = {"ref": ([a, b], b), "one snapshot": ([a], None), "two snapshots, no ref": ([a, b], None),
              "nothing cached": ([], None)}[case]
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(_fake_hub_cache(tmp_path, "org/model", *layout)))
    assert checkpoint_identity("org/model", commit="c" * 40)["commit"] == "c" * 40  # what the loaded config says
    if case == "ref":
        assert checkpoint_identity("org/model")["commit"] == b
    elif case == "one snapshot":
        assert checkpoint_identity("org/model")["commit"] == a
    else:
        with pytest.raises(ModelLoadError, match="cannot tell which revision of hub id 'org/model'"):
            checkpoint_identity("org/model")


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_hub_and_uncached_checkpoint_fail_at_once(tmp_path, monkeypatch):
    from huggingface_hub import constants

    for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    port = _closed_port()
    monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
    monkeypatch.setattr(constants, "ENDPOINT", f"http://127.0.0.1:{port}")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(ModelLoadError) as caught:
        load_model("blip2:Salesforce/blip2-itm-vit-g-coco", device="cpu")
    message = str(caught.value)
    assert "'Salesforce/blip2-itm-vit-g-coco'" in message and "not in the local Hugging Face cache" in message
    assert f"http://127.0.0.1:{port} cannot be reached" in message
    assert "hf download Salesforce/blip2-itm-vit-g-coco" in message and "local checkpoint folder" in message
    assert "\n" not in message
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(ModelLoadError, match="offline mode is set"):
        load_model("blip2:Salesforce/blip2-itm-vit-g-coco", device="cpu")


@pytest.mark.parametrize("spec", ["./no/such/folder", "no/such/folder", "~/no-such-checkpoint", "/no/such"])
def test_a_missing_folder_is_named_as_a_folder(spec):
    with pytest.raises(SpecError, match=f"^blip2 checkpoint local:{os.path.expanduser(spec)}: no such folder$"):
        load_model(f"blip2:local:{spec}", device="cpu")


def test_unreachable_hub_loads_a_cached_checkpoint_and_keys_its_commit(tiny_blip2, base_key, tmp_path, monkeypatch):
    from huggingface_hub import constants

    commit = "0123456789abcdef0123456789abcdef01234567"
    cache = tmp_path / "hub"
    repo = cache / "models--org--tiny-blip2"
    shutil.copytree(tiny_blip2, repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    port = _closed_port()
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
    monkeypatch.setattr(constants, "ENDPOINT", f"http://127.0.0.1:{port}")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    model = load_model("blip2:org/tiny-blip2", device="cpu")
    assert model.describe()["weights"] == {"hub": "org/tiny-blip2", "commit": commit, "adapter": None}
    assert _key(model) != base_key


class _Described:
    """Only what `settings_key` reads of a model: its description."""

    def describe(self) -> dict:
        return {"backend": "blip2", "weights": {"model.safetensors": "0123456789abcdef0123456789abcdef"},
                "dtype": "float32", "device": "cpu", "features": 3, "scoring": {"matmul": "highest"}}


@pytest.mark.parametrize("settings, keep, key", [
    (ProjectionSettings("cube", 32, "bilinear"), "all", "c55da70f110ef0d2"),
    (ProjectionSettings("cube", 32, "bilinear"), "embeddings", "57a689fb8de87fe2"),
    (ProjectionSettings("frames"), "all", "c64f106b3132c384"),
    (ProjectionSettings("ring:8", 64, "nearest"), "embeddings", "54cff3f11abde5eb"),
])
def test_keys_and_frame_hashes_are_those_the_code_before_the_store_package_computed(settings, keep, key, tmp_path):
    """Values computed by the code of commit 1b49b0d (before `omnieqa.store`): a memory built then keeps its key,
    and its frames their hashes, so it opens without re-encoding."""
    from omnieqa.store import file_hash

    assert settings_key(_Described(), settings, keep) == key
    frame = tmp_path / "frame.bin"
    frame.write_bytes(bytes(range(256)) * 3)
    assert file_hash(frame) == "e0892860f9fc0da273b9db57e857c19a"
