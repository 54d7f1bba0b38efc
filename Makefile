# Two commands for a new user: `make demo` and `make test`. Both create .venv when it is missing and install the
# package into it once; the stamp file makes a second run skip every install step.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.omnieqa-installed
# The CPU build that these machines carry on local disk. Installed only when the venv has no torch at all, so a
# GPU user's own CUDA build (installed into .venv before `make`) is kept.
TORCH_PIN ?= torch==2.13.0
DEMO_OUT ?= runs/demo
PIP := $(PY) -m pip --disable-pip-version-check -q

.PHONY: demo test install bench clean

install: $(STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	@$(PY) -c "import torch" 2>/dev/null || { echo "installing $(TORCH_PIN) (CPU build)"; $(PIP) install "$(TORCH_PIN)" 2>&1 | grep -v "^WARNING: Location" || true; $(PY) -c "import torch" 2>/dev/null; }
	@echo "installing omnieqa and its dependencies into $(VENV)"
	@$(PIP) install -e ".[test,ray]" 2>&1 | grep -v "^WARNING: Location" || true
	@$(PY) -c "import omnieqa, torch, cv2, py360convert" && touch $(STAMP)

DEMO_QUESTION ?= Where is the sofa?
# lite has no match probability: gamma thresholds its score, P(view label = question label); 0.01 is 10x chance.
demo: $(STAMP)
	$(VENV)/bin/omnieqa ingest examples/sample_episode --out $(DEMO_OUT) --model lite --cache runs/cache
	$(VENV)/bin/omnieqa select examples/sample_episode "$(DEMO_QUESTION)" --model lite --gamma 0.01 \
		--cache runs/cache --out $(DEMO_OUT)/select

test: $(STAMP)
	$(PY) -m pytest -q

$(VENV)/.omnieqa-bench: $(STAMP)
	@$(PIP) install -e ".[test,ray,bench]" 2>&1 | grep -v "^WARNING: Location" || true
	@touch $@

bench: $(VENV)/.omnieqa-bench
	$(PY) benchmarks/projection.py
	$(PY) benchmarks/selection_latency.py
	$(PY) benchmarks/answer_latency.py --arch tiny
	$(PY) benchmarks/train_step.py

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
