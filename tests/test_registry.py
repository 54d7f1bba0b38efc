"""omnieqa.registry: every registered part builds from its spec, specs round-trip through their configs, sources
say what they are (local: folder or hub id), unknown names list the registered ones, and a user's own entry is
selected by name like a built-in one."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest
from typer.testing import CliRunner

from omnieqa import registry
from omnieqa.answer import BlindAnswerer, load_answerer
from omnieqa.answer.spec import check_answerer_spec
from omnieqa.config import SelectorConfig, load_preset
from omnieqa.episode import load_episode
from omnieqa.errors import ParameterError
from omnieqa.layouts import CUBE, Layout, ViewSpec, check_candidates, parse_layout
from omnieqa.memory import ProjectionSettings, settings_key
from omnieqa.models import Source, SpecError, load_model, parse_spec
from omnieqa.pipeline import Pipeline
from omnieqa.selectors import run_selector
from omnieqa.views import CandidateView

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_qwen2(tmp_path_factory):
    from omnieqa.testing import make_tiny_qwen_vl

    return make_tiny_qwen_vl(tmp_path_factory.mktemp("qwen2"), "2")


@pytest.fixture
def own_entries(monkeypatch):
    """The registry as it is, restored after the test (a test's own entries do not leak into others)."""
    for kind in registry.KINDS:
        registry.names(kind)  # the built-in entries, registered
        monkeypatch.setitem(registry._ENTRIES, kind, dict(registry._ENTRIES[kind]))


def test_every_registered_model_builds_from_its_spec(tiny_blip2, tiny_clip, tiny_siglip):
    specs = {"blip2": f"blip2:local:{tiny_blip2}", "clip": f"clip:local:{tiny_clip}",
             "siglip": f"siglip:local:{tiny_siglip}", "lite": "lite", "caption": "caption:openai:captioner"}
    assert set(specs) == set(registry.names("model")), "a new entry needs its spec here"
    for name, spec in specs.items():
        model = load_model(spec, device="cpu")
        assert model.spec == spec and model.describe()["kind"] == name
        assert isinstance(parse_spec(spec), registry.get("model", name).config_cls)


def test_every_registered_answerer_and_layout_builds(tiny_qwen2, tmp_path):
    answerers = {"hf": f"hf:local:{tiny_qwen2}", "openai": "openai:some-model", "blind": "blind:openai:some-model"}
    assert set(answerers) == set(registry.names("answerer"))
    for name, spec in answerers.items():
        assert load_answerer(spec, device="cpu").spec == spec
    assert isinstance(load_answerer("blind:openai:m"), BlindAnswerer)
    (tmp_path / "ring.json").write_text('[{"yaw_deg": 0}, {"yaw_deg": 180}]')
    layouts = {"cube": ("cube", CUBE.names), "ring": ("ring:2", ("front", "back", "top", "bottom")),
               "views": ("views:y45p0f60", ("y45p0f60",)), "local": (f"local:{tmp_path}/ring.json", ("front", "back"))}
    assert set(layouts) == set(registry.names("layout"))
    for spec, names in layouts.values():
        assert parse_layout(spec).names == names


def test_every_registered_selector_runs_through_run_selector():
    assert set(registry.names("selector")) == {"uniform", "top_k", "dags", "mmr"}
    views = [CandidateView(f, face) for f in range(4) for face in CUBE.names]
    relevance = np.linspace(0.0, 1.0, len(views))
    embeddings = np.eye(len(views))
    for name in registry.names("selector"):
        selection = run_selector(SelectorConfig(name=name), views, 3, relevance, embeddings)
        assert len(selection.indices) == 3
    with pytest.raises(SpecError, match="^unknown selector 'best'; the registered selectors are uniform, top_k, "
                                        "dags, mmr$"):
        run_selector(SelectorConfig.model_construct(name="best", uniform="index"), views, 3, relevance, embeddings)


@pytest.mark.parametrize("spec, canonical", [
    ("blip2", "blip2:Salesforce/blip2-itm-vit-g-coco"),
    ("blip2:hf:Salesforce/blip2-itm-vit-g-coco", "blip2:Salesforce/blip2-itm-vit-g-coco"),
    ("clip: hf:openai/clip-vit-base-patch32", "clip:openai/clip-vit-base-patch32"),
    ("siglip:google/siglip-base-patch16-224", "siglip:google/siglip-base-patch16-224"),
    ("lite", "lite"),
    ("caption:hf:hf:Qwen/Qwen2.5-VL-7B-Instruct", "caption:hf:Qwen/Qwen2.5-VL-7B-Instruct"),
    ("caption:blind:openai:gpt-4o", "caption:blind:openai:gpt-4o"),
])
def test_model_specs_round_trip_through_their_configs(spec, canonical):
    config = parse_spec(spec)
    assert str(config) == canonical and parse_spec(str(config)) == config


def test_folder_specs_round_trip(tmp_path):
    (tmp_path / "ckpt").mkdir(), (tmp_path / "lora").mkdir()
    for spec in (f"blip2:local:{tmp_path}/ckpt+local:{tmp_path}/lora", f"clip:local:{tmp_path}/ckpt",
                 f"caption:hf:local:{tmp_path}/ckpt"):
        assert str(parse_spec(spec)) == spec and parse_spec(str(parse_spec(spec))) == parse_spec(spec)
    for spec in (f"hf:local:{tmp_path}/ckpt", f"blind:hf:local:{tmp_path}/ckpt", "openai:/models/served-by-path"):
        assert str(check_answerer_spec(spec)) == spec
    for spec in ("cube", "ring:8", "views:y0p0f90,top"):
        assert str(registry.parse("layout", spec)) == spec


@pytest.mark.parametrize("kind, what", [("model", "relevance model"), ("answerer", "answerer"),
                                        ("layout", "layout")])
def test_an_unknown_name_is_one_line_listing_the_registered_names(kind, what):
    with pytest.raises(SpecError) as info:
        registry.parse(kind, "nope:x")
    assert str(info.value) == f"{what} spec 'nope:x': unknown {what} 'nope'; the registered {what}s are " \
                              f"{', '.join(registry.names(kind))}"


def test_a_path_is_never_taken_for_a_hub_id(tmp_path, monkeypatch):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    monkeypatch.chdir(tmp_path)
    for bare in (str(folder), "./ckpt", "~/no-such-checkpoint", "/no/such"):
        with pytest.raises(SpecError, match=f"^clip checkpoint '{bare}' is a path, not a hub id: write local:{bare}$"):
            parse_spec(f"clip:{bare}")
    # a relative folder named like a hub id: transformers would load the folder, so hf: refuses it
    (tmp_path / "org" / "model").mkdir(parents=True)
    with pytest.raises(SpecError, match="'org/model' is a path, not a hub id: write local:org/model"):
        check_answerer_spec("hf:hf:org/model")
    assert parse_spec("clip:local:org/model").source == Source("local", "org/model")
    with pytest.raises(SpecError, match=f"^hf answerer checkpoint local:{tmp_path}/gone: no such folder$"):
        check_answerer_spec(f"hf:local:{tmp_path}/gone")
    with pytest.raises(SpecError, match="the LoRA adapter after '\\+' is a folder: write \\+local:lora$"):
        parse_spec("blip2:Salesforce/blip2-itm-vit-g-coco+lora")
    with pytest.raises(ParameterError, match=f"write local:{tmp_path}/layout.json for a layout file"):
        parse_layout(f"{tmp_path}/layout.json")


def test_select_refuses_a_bare_folder_in_one_line_before_loading(tiny_blip2, sample_episode_dir, tmp_path):
    from omnieqa.cli import app

    result = runner.invoke(app, ["select", str(sample_episode_dir), "where is the bed?", "--model",
                                 f"blip2:{tiny_blip2}", "--cache", str(tmp_path / "cache"), "-q"])
    assert result.exit_code == 2 and result.output.strip() == \
        f"error: blip2 checkpoint '{tiny_blip2}' is a path, not a hub id: write local:{tiny_blip2}"
    assert not (tmp_path / "cache").exists()


def test_local_and_the_old_bare_folder_describe_the_same_checkpoint(tiny_blip2, tiny_clip, tiny_qwen2):
    """Memory keys derive from describe(): the old spelling (the folder given bare, which the constructors still
    take) and local:<folder> must key the same memory, or every user's cache would encode again."""
    from omnieqa.models import Blip2Relevance, ClipRelevance

    settings = ProjectionSettings("cube", 32)
    for spec, old in [(f"blip2:local:{tiny_blip2}", Blip2Relevance(str(tiny_blip2), device="cpu")),
                      (f"clip:local:{tiny_clip}", ClipRelevance(str(tiny_clip), device="cpu"))]:
        new = load_model(spec, device="cpu")
        assert new.describe() == old.describe() and new.spec == old.spec == spec
        assert settings_key(new, settings, "all") == settings_key(old, settings, "all")
    caption = load_model(f"caption:hf:local:{tiny_qwen2}", device="cpu")
    assert caption.spec == f"caption:hf:local:{tiny_qwen2}"
    assert caption.describe()["answerer"]["spec"] == f"hf:{tiny_qwen2}"  # the spelling its keys were made with


def test_listing_is_the_registry(own_entries):
    rows = registry.listing()
    assert [(r["kind"], r["name"]) for r in rows] == [(k, n) for k in registry.KINDS for n in registry.names(k)]
    for row in rows:
        entry = registry.get(row["kind"], row["name"])
        assert row == {"kind": entry.kind, "name": entry.name, "needs": entry.needs, "description": entry.description}
        assert row["needs"] and row["description"]
    assert next(r for r in rows if r["name"] == "lite")["needs"].startswith("onnxruntime")
    assert "OpenAI-compatible server" in next(r for r in rows if r["name"] == "openai")["needs"]
    registry.register("model", "mine", object, lambda config, **kw: None, "nothing", "a test's model")
    assert registry.listing()[len(registry.names("model")) - 1] == {"kind": "model", "name": "mine",
                                                                     "needs": "nothing",
                                                                     "description": "a test's model"}


@dataclass(frozen=True)
class FolderBlip2:
    """A user's entry, as open_clip's add_model_config adds a config: `tiny-blip2:<seed>` names a checkpoint
    folder the user keeps (here: the test's tiny BLIP-2)."""

    name: str
    seed: int

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "FolderBlip2":
        if not rest.isdigit():
            raise SpecError(f"model spec {name}:{rest}: {name}:<seed>")
        return cls(name, int(rest))

    def __str__(self) -> str:
        return f"{self.name}:{self.seed}"


def test_a_users_own_entries_are_selected_by_name(own_entries, tiny_blip2, sample_episode_dir, tmp_path):
    from omnieqa.models import Blip2Relevance

    registry.register("model", "tiny-blip2", FolderBlip2, lambda config, **kw: Blip2Relevance(str(tiny_blip2), **kw),
                      "the tiny BLIP-2 of the tests", "a test's model")
    diagonal = Layout("views:y45p20f90,y-135p-20f90", (ViewSpec(45, 20), ViewSpec(-135, -20)))

    @dataclass(frozen=True)
    class Diagonal:
        name: str

        @classmethod
        def from_spec(cls, name, rest):
            return cls(name)

        def __str__(self):
            return self.name

    registry.register("layout", "diagonal", Diagonal, lambda config: diagonal, "nothing", "two diagonal views")
    assert "tiny-blip2" in registry.names("model") and check_candidates("diagonal") == diagonal.spec
    config = load_preset("ours").override(model="tiny-blip2:0", candidates="diagonal", face_size=32, k=2)
    result = Pipeline(config, device="cpu", cache_dir=tmp_path / "cache", show_progress=False).select(
        load_episode(sample_episode_dir), "where is the bed?")
    assert {v.face for v in result.views} == {"y45p20f90", "y-135p-20f90"} and len(result.selected) == 2
    assert result.config["model"]["spec"] == f"blip2:local:{tiny_blip2}"
    with pytest.raises(SpecError, match="tiny-blip2:<seed>"):
        parse_spec("tiny-blip2:x")
    with pytest.raises(SpecError, match="without ':'"):
        registry.register("model", "a:b", FolderBlip2, lambda config, **kw: None, "", "")


def test_looking_a_layout_up_imports_no_torch():
    import subprocess
    import sys

    code = ("import sys; from omnieqa import registry; registry.listing(); from omnieqa.models import parse_spec; "
            "parse_spec('blip2'); assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ})


def test_a_run_resumes_with_its_answerer_however_its_source_is_spelled(tmp_path):
    import json

    from omnieqa.evaluation.openeqa import Question
    from omnieqa.evaluation.runs import check_run

    out = tmp_path / "predictions.jsonl"
    out.write_text(json.dumps({"question_id": "q1", "method": "multi-frame", "k": 1, "setting": "original",
                               "answerer": "hf:org/vlm"}) + "\n")  # records name answerer.spec, the canonical one
    questions = [Question(question_id="q1", question="where?", answer="here", category="c",
                          episode_history="hm3d-v0/000-hm3d-x")]
    run = ([questions, ["multi-frame"], [1], ["original"], tmp_path / "frames", out],
           {"cache_dir": tmp_path / "cache"})
    check_run(*run[0], **run[1], answerer="hf:hf:org/vlm")  # the same answerer, its hub id written hf:
    with pytest.raises(ParameterError, match="made with --answerer hf:org/vlm; this run asks for openai:other"):
        check_run(*run[0], **run[1], answerer="openai:other")


def test_the_built_in_relevance_models_list_in_their_order_whichever_module_loads_first():
    import subprocess
    import sys

    for first in ("omnieqa.answer.spec", "omnieqa.models.spec", "omnieqa.registry"):
        out = subprocess.run([sys.executable, "-c", f"import {first}; from omnieqa import registry; "
                              "print(','.join(registry.names('model')))"], capture_output=True, text=True, check=True)
        assert out.stdout.strip() == "blip2,clip,siglip,lite,caption", first


def test_a_users_entry_registered_before_any_lookup_replaces_the_built_in_of_its_name():
    import subprocess
    import sys

    code = ("from omnieqa import registry\n"
            "registry.register('selector', 'dags', object, lambda c, **k: 'mine', 'nothing', 'my dags')\n"
            "print(registry.get('selector', 'dags').description, ','.join(registry.names('selector')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["my", "dags", "uniform,top_k,dags,mmr"]
