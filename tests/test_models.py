"""Relevance models against their own transformers `forward`, through specs and `from_pretrained`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omnieqa.models import Source, SpecError, load_model, parse_spec
from omnieqa.models.blip2 import lavis_text

QUESTIONS = ["Where is the red sofa?", "how many people are in the kitchen", "Is there a (blue) car: yes or no!"]


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(7)
    return [rng.integers(0, 256, (48, 48, 3), dtype=np.uint8) for _ in range(5)]


def _reference_itm(model, views, question):
    """(N, 2) logits of the unmodified transformers forward with the ITM head, on the same pixels and text."""
    pixels = model.transform(views, model.device, model.dtype)
    tokens = model.tokenize([question] * len(views))
    with torch.no_grad():
        out = model.model(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"],
                          pixel_values=pixels, use_image_text_matching_head=True)
    return out.logits_per_image


def test_blip2_kept_states_equal_the_full_forward(tiny_blip2, views):
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    features = model.encode(views)
    assert features["vision"].shape == (5, 17, 32) and features["embedding"].shape == (5, 32)
    scores = model.score(features, QUESTIONS)
    assert scores.score.shape == (3, 5) and scores.probability.shape == (3, 5)
    for q, question in enumerate(QUESTIONS):
        ref = _reference_itm(model, views, question)
        np.testing.assert_allclose(scores.score[q], (ref[:, 1] - ref[:, 0]).numpy(), atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(scores.probability[q], ref.softmax(-1)[:, 1].numpy(), atol=1e-5, rtol=1e-5)
    assert np.ptp(scores.score) > 0.1, "scores must depend on the image and question"


def test_blip2_embedding_is_mean_of_query_outputs(tiny_blip2, views):
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    captured = {}
    hook = model.model.vision_projection.register_forward_hook(lambda m, args, out: captured.update(q=args[0]))
    try:  # the image-only Q-Former pass of transformers' own ITC forward feeds vision_projection
        tokens = model.tokenize(QUESTIONS[:1])
        with torch.no_grad():
            model.model(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"],
                        pixel_values=model.transform(views, model.device), use_image_text_matching_head=False)
    finally:
        hook.remove()
    expected = torch.nn.functional.normalize(captured["q"].mean(dim=1), dim=-1).numpy()
    got = model.embed(model.encode(views))
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)
    assert model.redundancy is None  # MMR weighs this embedding's cosine, as the paper does


def test_scoring_precision_is_scoped(tiny_blip2, views):
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu", matmul_precision="high")
    before = torch.get_float32_matmul_precision()
    model.score(model.encode(views), QUESTIONS[:1])
    assert torch.get_float32_matmul_precision() == before and model.matmul_precision == "high"
    assert load_model(f"blip2:local:{tiny_blip2}", device="cpu").matmul_precision == "highest"


def test_blip2_text_follows_lavis():
    assert lavis_text('Where is the "blue" mug?!') == "where is the blue mug?"
    assert lavis_text("  A; B:  c~(d)  ") == "a b c d"
    long = " ".join(f"w{i}" for i in range(80))
    assert lavis_text(long).split() == long.split()[:50]


def test_blip2_question_tokens_are_not_dropped(tiny_blip2, views):
    # The pitfall: a model that slices off num_query_tokens text positions would make every question score the
    # same as the empty one. Different questions must score differently.
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    scores = model.score(model.encode(views), ["red sofa", "kitchen window", ""])
    assert not np.allclose(scores.score[0], scores.score[2]) and not np.allclose(scores.score[1], scores.score[2])


def test_lora_adapter_changes_scores_and_equals_merged_model(tiny_blip2, tmp_path, views):
    from peft import LoraConfig, get_peft_model
    from transformers import Blip2ForImageTextRetrieval

    from omnieqa.training.lora import QFORMER_LORA_TARGETS

    base = Blip2ForImageTextRetrieval.from_pretrained(tiny_blip2)
    peft_model = get_peft_model(base, LoraConfig(r=16, lora_alpha=32, target_modules=QFORMER_LORA_TARGETS,
                                                 modules_to_save=["itm_head"]))
    targeted = {n.rsplit(".", 1)[0] for n, _ in peft_model.named_parameters() if "lora_A" in n}
    assert any("crossattention.attention.key" in n for n in targeted)
    assert any("intermediate_query.dense" in n for n in targeted) and any("output_query.dense" in n for n in targeted)
    assert not any("vision_model" in n for n in targeted)
    torch.manual_seed(1)
    with torch.no_grad():
        for name, p in peft_model.named_parameters():
            if "lora_B" in name or "modules_to_save" in name:
                p.add_(torch.randn_like(p) * 0.2)
    adapter = tmp_path / "adapter"
    peft_model.save_pretrained(adapter)
    merged = peft_model.merge_and_unload().eval()

    plain = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    adapted = load_model(f"blip2:local:{tiny_blip2}+local:{adapter}", device="cpu")
    assert adapted.describe()["weights"] != plain.describe()["weights"]
    features = adapted.encode(views)  # the vision tower is frozen: its states are the base model's
    torch.testing.assert_close(features["vision"], plain.encode(views)["vision"])
    got = adapted.score(features, QUESTIONS)
    assert not np.allclose(got.score, plain.score(features, QUESTIONS).score, atol=1e-3)
    pixels = adapted.transform(views, adapted.device)
    for q, question in enumerate(QUESTIONS):
        tokens = adapted.tokenize([question] * len(views))
        with torch.no_grad():
            ref = merged(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"],
                         pixel_values=pixels, use_image_text_matching_head=True).logits_per_image
        np.testing.assert_allclose(got.score[q], (ref[:, 1] - ref[:, 0]).numpy(), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("kind", ["clip", "siglip"])
def test_dual_encoders_equal_their_forward(kind, tiny_clip, tiny_siglip, views):
    folder = tiny_clip if kind == "clip" else tiny_siglip
    model = load_model(f"{kind}:local:{folder}", device="cpu")
    features = model.encode(views)
    scores = model.score(features, QUESTIONS)
    pixels = model.transform(views, model.device)
    padding = "max_length" if kind == "siglip" else "longest"
    tokens = model.tokenizer(QUESTIONS, padding=padding, truncation=True, max_length=16, return_tensors="pt")
    tokens = {k: v for k, v in tokens.items() if k in ("input_ids", "attention_mask")}
    with torch.no_grad():
        out = model.model(pixel_values=pixels, **tokens)
    logits = out.logits_per_text.numpy()  # (Q, N)
    if kind == "clip":
        np.testing.assert_allclose(scores.score, logits / model.model.logit_scale.exp().item(), atol=1e-5)
        assert scores.probability is None
    else:
        np.testing.assert_allclose(scores.probability, 1 / (1 + np.exp(-logits)), atol=1e-5)
        cos = (logits - model.model.logit_bias.item()) / model.model.logit_scale.exp().item()
        np.testing.assert_allclose(scores.score, cos, atol=1e-5)
    emb = model.embed(features)
    np.testing.assert_allclose(emb, torch.nn.functional.normalize(out.image_embeds, dim=-1).numpy(), atol=1e-5)
    assert model.redundancy is None  # no fitted map in the folder: MMR weighs the cosine


@pytest.mark.parametrize("kind", ["blip", "clip", "siglip"])
def test_torch_preprocessing_follows_the_checkpoint_processor(kind, tiny_blip2, tiny_clip, tiny_siglip):
    from transformers import AutoImageProcessor

    from omnieqa.models.preprocess import ImageTransform

    folder = {"blip": tiny_blip2, "clip": tiny_clip, "siglip": tiny_siglip}[kind]
    processor = AutoImageProcessor.from_pretrained(folder)
    rng = np.random.default_rng(3)
    # smooth images: PIL and torch antialiased filters differ only on high-frequency content
    base = rng.integers(0, 256, (6, 6, 3)).astype(np.float32)
    import cv2

    views = [np.clip(cv2.resize(base, (96, 80), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)] * 2
    ours = ImageTransform.from_processor(processor)(views, torch.device("cpu"))
    theirs = processor(images=views, return_tensors="pt")["pixel_values"]
    assert ours.shape == theirs.shape
    assert (ours - theirs).abs().mean() < 0.02


def test_spec_parsing(tmp_path):
    assert str(parse_spec("blip2:Salesforce/blip2-itm-vit-g-coco")) == "blip2:Salesforce/blip2-itm-vit-g-coco"
    (tmp_path / "base+1").mkdir(), (tmp_path / "ft").mkdir()  # a '+' in a folder's name stays in it
    spec = parse_spec(f"blip2:local:{tmp_path}/base+1+local:{tmp_path}/ft")
    assert (spec.name, spec.source, spec.adapter) == ("blip2", Source("local", f"{tmp_path}/base+1"),
                                                      Source("local", f"{tmp_path}/ft"))
    assert parse_spec("blip2").source == parse_spec("blip2:hf:Salesforce/blip2-itm-vit-g-coco").source == \
        Source("hf", "Salesforce/blip2-itm-vit-g-coco")
    assert parse_spec("lite").name == "lite"
    assert parse_spec("siglip:google/siglip-base-patch16-224").source.location == "google/siglip-base-patch16-224"
    for bad, message in [("blip3:x", "^relevance model spec 'blip3:x': unknown relevance model 'blip3'; the "
                                     "registered relevance models are blip2, clip, siglip, lite, caption$"),
                         ("clip", "needs a checkpoint"), ("clip:a+b", "not a hub id"),
                         ("lite:x", "takes no checkpoint"), ("blip2:x/y+/ad", r"is a folder: write \+local:/ad$")]:
        with pytest.raises(SpecError, match=message):
            parse_spec(bad)


def test_missing_checkpoint_names_it(tmp_path):
    from omnieqa.models.hub import ModelLoadError

    (tmp_path / "empty").mkdir()  # a folder with no checkpoint in it (a missing one: test_keys)
    with pytest.raises(ModelLoadError, match="empty"):
        load_model(f"blip2:local:{tmp_path / 'empty'}", device="cpu")


def test_blip2_fp16_vision_leaves_everything_after_it_fp32(tiny_blip2, views):
    # The GPU code path (fp16 vision), forced on the CPU. Its scores must equal full fp32 scoring of the same fp16
    # vision states cast up, i.e. LAVIS's exact fp32 after the vision encoder.
    half = load_model(f"blip2:local:{tiny_blip2}", device="cpu", dtype=torch.float16)
    full = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    assert half.model.vision_model.embeddings.patch_embedding.weight.dtype == torch.float16
    for name, module in [("query_tokens", half.model), ("qformer", half.model.qformer),
                         ("embeddings", half.model.embeddings), ("itm_head", half.model.itm_head),
                         ("vision_projection", half.model.vision_projection),
                         ("text_projection", half.model.text_projection)]:
        params = [module.query_tokens] if name == "query_tokens" else list(module.parameters())
        assert all(p.dtype == torch.float32 for p in params), name
    features = half.encode(views)
    assert features["vision"].dtype == torch.float16
    upcast = {**features, "vision": features["vision"].float()}
    got, reference = half.score(features, QUESTIONS), full.score(upcast, QUESTIONS)
    np.testing.assert_allclose(got.score, reference.score, atol=1e-6, rtol=0)
    np.testing.assert_allclose(got.probability, reference.probability, atol=1e-6, rtol=0)
    with torch.no_grad():
        fp32_queries = full.model.qformer(query_embeds=full.model.query_tokens.expand(len(views), -1, -1),
                                          encoder_hidden_states=upcast["vision"]).last_hidden_state
    np.testing.assert_allclose(half.embed(features), full.embed({"embedding": fp32_queries.mean(dim=1)}),
                               atol=1e-6)
