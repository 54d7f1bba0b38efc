"""Fine-tuning: the loss against the paper's equation, learning on synthetic VQAv2, exact resume, the filter."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from chat_server import ChatServer, completion
from omnieqa.cli import app
from omnieqa.testing import make_vqav2
from omnieqa.training.loss import supcon_itm_loss
from omnieqa.training.trainer import Example, TrainConfig, Trainer, TrainingError, split_by_image, validation_counts
from omnieqa.training.vqav2 import DatasetError, load_pairs


def literal_loss(s, questions):
    """The paper's equations written out with loops."""
    B = len(questions)
    M = [[1.0 if questions[i] == questions[j] else 0.0 for j in range(B)] for i in range(B)]
    i2t = -sum(math.log(sum(M[i][j] * math.exp(s[i][j]) for j in range(B)) /
                        sum(math.exp(s[i][j]) for j in range(B))) for i in range(B)) / B
    t2i = -sum(math.log(sum(M[i][j] * math.exp(s[i][j]) for i in range(B)) /
                        sum(math.exp(s[i][j]) for i in range(B))) for j in range(B)) / B
    return (i2t + t2i) / 2


@pytest.mark.parametrize("seed", range(6))
def test_loss_equals_the_papers_equation(seed):
    rng = np.random.default_rng(seed)
    b = int(rng.integers(2, 9))
    questions = [f"q{int(v)}" for v in rng.integers(0, max(1, b // 2), b)]  # several positives per row
    scores = rng.normal(scale=3.0, size=(b, b))
    got = supcon_itm_loss(torch.tensor(scores), questions).item()
    assert got == pytest.approx(literal_loss(scores.tolist(), questions), rel=1e-10)


def test_loss_gradient_by_gradcheck():
    questions = ["a", "b", "a", "c", "b"]
    scores = torch.randn(5, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s: supcon_itm_loss(s, questions), (scores,))


@pytest.fixture(scope="module")
def vqa(tmp_path_factory):
    return make_vqav2(tmp_path_factory.mktemp("vqav2"), n_images=24)


@pytest.fixture(scope="module")
def colour_vqa(tmp_path_factory):
    return make_vqav2(tmp_path_factory.mktemp("vqav2_colour"), n_images=96)


def _examples(vqa, keep=lambda question: "picture" not in question):
    return [Example(p.image, p.question) for p in load_pairs(vqa) if keep(p.question)]


def _colour_examples(vqa):
    """The colour question of each of many images ("is there a red shape?"): a learning signal the tiny model
    picks up within a test's budget; the structure of several questions per image is the `vqa` fixture's."""
    return _examples(vqa, keep=lambda question: question.startswith("is there a"))


def _config(tiny_blip2, **changes):
    base = dict(base=str(tiny_blip2), lr=3e-3, batch_size=8, epochs=8, val_fraction=0.25, qformer_chunk=24,
                checkpoint_every=1000, seed=7)
    return TrainConfig(**{**base, **changes})


def test_training_learns_and_touches_only_lora_and_itm_head(tiny_blip2, colour_vqa, tmp_path):
    trainer = Trainer(_config(tiny_blip2), _colour_examples(colour_vqa), tmp_path / "out", device="cpu",
                      show_progress=False)
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    untrained = trainer.validate()
    adapter = trainer.fit()
    trained = trainer.validate()
    assert trained["val_recall@1"] > untrained["val_recall@1"] + 0.3, (untrained, trained)
    assert trained["val_p_positive"] - trained["val_p_negative"] > 0.2
    losses = [json.loads(line)["loss"] for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()
              if "loss" in json.loads(line)]
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) - 0.2
    changed = {n for n, p in trainer.model.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert changed and all("lora_" in n or "modules_to_save" in n for n in changed), sorted(changed)[:5]
    assert any("itm_head" in n for n in changed)
    assert not any("vision_model" in n or "query_tokens" in n for n in changed)
    epochs = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()
              if "val_recall@1" in json.loads(line)]
    assert len(epochs) == 9  # before training, then once per epoch
    # the adapter loads for selection through the spec
    from omnieqa.models import load_model

    model = load_model(f"blip2:local:{tiny_blip2}+local:{adapter}", device="cpu")
    assert model.score(model.encode([np.zeros((48, 48, 3), np.uint8)]), ["is there a red shape?"]).score.shape == (1, 1)


def test_killed_training_resumes_to_the_same_adapter(tiny_blip2, vqa, tmp_path):
    from safetensors.torch import load_file

    cfg = _config(tiny_blip2, epochs=2, checkpoint_every=3, grad_accum=2)
    straight = Trainer(cfg, _examples(vqa), tmp_path / "a", device="cpu", show_progress=False).fit()
    Trainer(cfg, _examples(vqa), tmp_path / "b", device="cpu", show_progress=False).fit(stop_after=4)  # "killed"
    assert (tmp_path / "b" / "checkpoints" / "step-000003").is_dir()
    resumed = Trainer(cfg, _examples(vqa), tmp_path / "b", device="cpu", show_progress=False).fit()
    a = load_file(str(straight / "adapter_model.safetensors"))
    b = load_file(str(resumed / "adapter_model.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)


def test_vqav2_errors_name_the_file(vqa, tmp_path):
    with pytest.raises(DatasetError, match="v2_OpenEnded_mscoco_val_questions.json: file not found"):
        load_pairs(vqa, "val")
    with pytest.raises(DatasetError, match=r"COCO_train2014_000000000001\.jpg: COCO image not found"):
        load_pairs(vqa, "train", images=tmp_path)
    pairs = load_pairs(vqa)
    assert len(pairs) == 120 and pairs[0].question == "is there a red shape?"


def test_filter_caches_and_applies_the_verified_list(vqa, tmp_path):
    distinct = sorted({p.question for p in load_pairs(vqa)})
    reply = completion("\n".join(f"{i}: {'GENERIC' if 'picture' in q else 'SPECIFIC'}"
                                  for i, q in enumerate(distinct, 1)))
    with ChatServer([(200, reply, 0)]) as server:
        args = ["train", "filter", "--vqav2", str(vqa), "--judge", "openai:classifier", "--base-url", server.url,
                "--out", str(tmp_path), "-q"]
        first = CliRunner().invoke(app, args)
        assert first.exit_code == 0, first.output
        assert len(server.requests) == 1
        prompt = server.requests[0]["body"]["messages"][0]["content"][0]["text"]
        assert all(f"{i}. {q}" in prompt for i, q in enumerate(distinct, 1))
        assert f"120 pairs, {len(distinct)} distinct questions: 1 GENERIC" in first.output
        second = CliRunner().invoke(app, args)
        assert second.exit_code == 0 and len(server.requests) == 1, "the cache answers a restart"
    generic = (tmp_path / "generic_questions.txt").read_text().splitlines()
    labels = {json.loads(line)["question"]: json.loads(line)["label"]
              for line in (tmp_path / "question_labels.jsonl").read_text().splitlines()}
    assert generic == [q for q, label in labels.items() if label == "GENERIC"]
    verified = tmp_path / "verified.txt"
    verified.write_text("what is in the picture?\n")
    third = CliRunner().invoke(app, [*args, "--verified", str(verified)])
    assert third.exit_code == 0 and "120 pairs in, 96 out" in third.output
    kept = [json.loads(line) for line in (tmp_path / "train_pairs.jsonl").read_text().splitlines()]
    assert len(kept) == 96 and all("picture" not in k["question"] for k in kept)


def test_train_run_cli_writes_checkpoints_metrics_and_adapter(tiny_blip2, vqa, tmp_path):
    result = CliRunner().invoke(app, ["train", "run", "--vqav2", str(vqa), "--base", str(tiny_blip2), "--out",
                                      str(tmp_path), "--batch-size", "8", "--max-steps", "2", "--checkpoint-every",
                                      "1", "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step-000001", "step-000002"]
    steps = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()
             if "loss" in json.loads(line)]
    assert [s["step"] for s in steps] == [1, 2] and steps[0]["lr"] < steps[1]["lr"]  # warming up
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    assert f"blip2:local:{tiny_blip2}+local:{tmp_path / 'adapter'}" in result.output.replace("\n", "")


def test_fixture_has_vqav2s_structure(vqa):
    pairs = load_pairs(vqa)
    per_image = Counter(p.image_id for p in pairs)
    assert set(per_image.values()) == {5}
    images_per_text = Counter(p.question for p in pairs)
    assert max(images_per_text.values()) > 1 and min(images_per_text.values()) >= 1


def _perfect_logits(images, questions):
    """(B, B, 2) ITM logits of a scorer that is right about every pair: match exactly for the same image or the
    same question text."""
    b = len(images)
    match = torch.tensor([[images[i] == images[j] or questions[i] == questions[j] for j in range(b)]
                          for i in range(b)])
    return torch.stack([torch.zeros(b, b), torch.where(match, 8.0, -8.0)], dim=-1)


def test_validation_of_a_perfect_scorer_with_several_questions_per_image(vqa):
    examples = _examples(vqa)
    _, val = split_by_image(examples, 0.5, seed=7)
    hits = total = 0
    for start in range(0, len(val), 8):
        batch = val[start:start + 8]
        images, questions = [str(e.image) for e in batch], [e.question for e in batch]
        assert len(set(images)) < len(images), "a batch repeats images, as real VQAv2 batches do"
        batch_hits, pos, neg = validation_counts(_perfect_logits(images, questions), images, questions)
        hits, total = hits + batch_hits, total + len(batch)
        same_image = sum(a == b for a in images for b in images)
        assert pos.numel() >= same_image and pos.numel() + neg.numel() == len(batch) ** 2
        assert torch.all(pos > 0.99) and torch.all(neg < 0.01), "no same-image or same-text pair is a negative"
    assert hits == total


def test_trainer_validate_scores_a_perfect_scorer_at_recall_1(tiny_blip2, vqa, tmp_path, monkeypatch):
    """Through `Trainer.validate`: logits from a scorer that tells pairs apart by their real model inputs (the
    vision states of one image are identical, as are the tokens of one text)."""
    trainer = Trainer(_config(tiny_blip2, val_fraction=0.5), _examples(vqa), tmp_path, device="cpu",
                      show_progress=False)

    def oracle(vision, ids, mask, seed):
        b = vision.shape[0]
        same = torch.tensor([[torch.equal(vision[i], vision[j]) or torch.equal(ids[i], ids[j]) for j in range(b)]
                             for i in range(b)])
        return torch.stack([torch.zeros(b, b), torch.where(same, 8.0, -8.0)], dim=-1)

    monkeypatch.setattr(trainer, "logits_matrix", oracle)
    metrics = trainer.validate()
    assert metrics["val_recall@1"] == 1.0
    assert metrics["val_p_positive"] > 0.99 and metrics["val_p_negative"] < 0.01


def test_fewer_pairs_than_one_optimizer_step_is_an_error(tiny_blip2, vqa, tmp_path):
    examples = _examples(vqa)[:40]  # 10 images, 8 of them for training: 4 batches of 8, but not one step of 8 x 5
    with pytest.raises(TrainingError, match=r"32 training pairs are fewer than one optimizer step of "
                                            r"batch_size x grad_accum = 8 x 5 = 40"):
        Trainer(_config(tiny_blip2, grad_accum=5), examples, tmp_path, device="cpu", show_progress=False)
    assert Trainer(_config(tiny_blip2, grad_accum=4), examples, tmp_path, device="cpu",
                   show_progress=False).steps_per_epoch == 1


def test_vision_encoder_runs_under_the_training_autocast(tiny_blip2, vqa, tmp_path):
    trainer = Trainer(_config(tiny_blip2), _examples(vqa), tmp_path, device="cpu", show_progress=False)
    trainer.autocast = torch.autocast("cpu", dtype=torch.bfloat16)  # as the GPU's bf16 autocast
    seen = []
    trainer.inner.vision_model.register_forward_pre_hook(
        lambda module, args: seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"))))
    trainer.train_batch(trainer.train_set[:4], seed=0, scale=1.0)
    trainer.validate()
    assert seen and all(s == (True, torch.bfloat16) for s in seen)


def test_chunked_two_pass_gradient_equals_one_differentiable_pass(tiny_blip2, vqa, tmp_path):
    from omnieqa.models.blip2 import itm_logits

    trainer = Trainer(_config(tiny_blip2, qformer_chunk=5), _examples(vqa), tmp_path, device="cpu",
                      show_progress=False)
    trainer.model.eval()  # no dropout, so that both passes compute the same function
    batch = trainer.train_set[:6]
    questions = [e.question for e in batch]
    params = [(n, p) for n, p in trainer.model.named_parameters() if p.requires_grad]

    trainer.optimizer.zero_grad(set_to_none=True)
    chunked_loss = trainer.train_batch(batch, seed=0, scale=1.0)  # 36 pairs in 8 chunks of at most 5
    chunked = {n: p.grad.clone() for n, p in params if p.grad is not None}

    trainer.optimizer.zero_grad(set_to_none=True)
    vision = trainer._vision(batch)
    ids, mask = trainer._tokens(batch)
    pairs = trainer._pairs(len(batch))
    logits = itm_logits(trainer.inner, vision[pairs[:, 0]], ids[pairs[:, 1]], mask[pairs[:, 1]])
    loss = supcon_itm_loss((logits[:, 1] - logits[:, 0]).view(len(batch), len(batch)), questions)
    loss.backward()
    whole = {n: p.grad.clone() for n, p in params if p.grad is not None}

    assert chunked_loss == pytest.approx(loss.item(), abs=1e-6)
    assert chunked.keys() == whole.keys() and len(whole) > 10
    for name in whole:
        torch.testing.assert_close(chunked[name], whole[name], rtol=1e-4, atol=1e-6, msg=name)
