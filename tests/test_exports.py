"""Each subpackage exports its public pieces: every name in `__all__` imports, and is the defining module's own."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

PACKAGES = ("omnieqa.training", "omnieqa.evaluation", "omnieqa.answer", "omnieqa.models", "omnieqa.projection",
            "omnieqa.store")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_name_in_all_imports(package):
    module = importlib.import_module(package)
    assert len(module.__all__) == len(set(module.__all__)) >= 5
    for name in module.__all__:
        value = getattr(module, name)
        defined_in = getattr(value, "__module__", None)
        if defined_in is not None and defined_in.startswith(package + "."):
            assert getattr(importlib.import_module(defined_in), name) is value
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        getattr(module, "not_a_name")


def test_issue_7_names_import():
    code = ("from omnieqa.training import supcon_itm_loss, Trainer, TrainConfig, lora_config, load_pairs; "
            "from omnieqa.evaluation import LLMMatchJudge, load_questions, run_evaluation, write_report; "
            "from omnieqa.models import Blip2Relevance, load_model; from omnieqa.answer import OpenAIAnswerer")
    subprocess.run([sys.executable, "-c", code], check=True)
