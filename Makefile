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

.PHONY: demo test install bench bench-gpu clean chromium qemu

install: $(STAMP)

$(PY):
	$(PYTHON) -m venv $(VENV)

# The renderer (`omnieqa render`, its tests) needs libEGL and Mesa's llvmpipe: installed with apt-get where they
# are missing and we are root on a Debian-like system; otherwise the renderer names the package when it starts.
EGL_PACKAGES ?= libegl1 libgl1-mesa-dri

$(STAMP): pyproject.toml | $(PY)
	@{ ldconfig -p 2>/dev/null | grep -q "libEGL.so.1 " && ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; } || \
		{ [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && echo "installing $(EGL_PACKAGES)" && \
		  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(EGL_PACKAGES) >/dev/null; } || \
		echo "warning: libEGL/Mesa missing and not installable here; omnieqa render will name the packages"
	@$(PY) -c "import torch" 2>/dev/null || { echo "installing $(TORCH_PIN) (CPU build)"; $(PIP) install "$(TORCH_PIN)" 2>&1 | grep -v "^WARNING: Location" || true; $(PY) -c "import torch" 2>/dev/null; }
	@echo "installing omnieqa and its dependencies into $(VENV)"
	@$(PIP) install -e ".[test,render,serve,ray,recordings]" 2>&1 | grep -v "^WARNING: Location" || true
	@$(PY) -c "import omnieqa, torch, cv2, py360convert, moderngl, trimesh, fastapi" && touch $(STAMP)

DEMO_QUESTION ?= Where is the sofa?
# lite's match probability is calibrated to BLIP-2's, so the presets' thresholds apply as they are.
demo: $(STAMP)
	$(VENV)/bin/omnieqa ingest examples/sample_episode --out $(DEMO_OUT) --model lite --cache runs/cache
	$(VENV)/bin/omnieqa select examples/sample_episode "$(DEMO_QUESTION)" --model lite \
		--cache runs/cache --out $(DEMO_OUT)/select

# The service page's browser test drives Debian's Chromium: installed when missing and apt-get can run as root.
chromium:
	@if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
		echo "installing chromium (the service page's browser test)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; fi

# The test that lite's int8 model computes the same features on a CPU without VNNI runs it on qemu-user's emulated
# Haswell: installed when missing on x86-64 where apt-get can run as root (elsewhere that one test is skipped).
qemu:
	@if ! command -v qemu-x86_64 >/dev/null && [ "$$(uname -m)" = x86_64 ] && command -v apt-get >/dev/null && \
		[ "$$(id -u)" = 0 ]; then echo "installing qemu-user (lite's int8 test on an emulated CPU)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user >/dev/null; fi

# The tests wait for events (a line, a file), never for a deadline, so they run side by side: one worker per core
# (pytest-xdist), at most 4; the Ray tests share one worker and its cluster (tests/conftest.py). On 2 cores the
# suite takes about 4 minutes instead of 6.5.
test: $(STAMP) chromium qemu
	$(PY) -m pytest -q --numprocesses auto --maxprocesses 4 --dist loadgroup

$(VENV)/.omnieqa-bench: $(STAMP)
	@$(PIP) install -e ".[test,render,serve,ray,recordings,bench]" 2>&1 | grep -v "^WARNING: Location" || true
	@touch $@

bench: $(VENV)/.omnieqa-bench
	$(PY) benchmarks/projection.py
	$(PY) benchmarks/selection_latency.py
	$(PY) benchmarks/answer_latency.py --arch tiny
	$(PY) benchmarks/train_step.py
	$(PY) benchmarks/evidence.py
	$(PY) benchmarks/lite_speed.py
	$(PY) benchmarks/startup.py

# Every GPU measurement in one table (benchmarks/gpu.py), written as JSON to BENCH_GPU_OUT. It installs nothing:
# a borrowed GPU machine has its own CUDA torch and no package index, so it runs the first Python that has torch
# (this venv's, else $(PYTHON)) on the checkout's src/. Without CUDA: the correctness part on CPU fallbacks only.
BENCH_GPU_OUT ?= runs/bench-gpu.json
BENCH_GPU_PY ?= $(shell $(PY) -c "import torch" 2>/dev/null && echo $(PY) || echo $(PYTHON))
bench-gpu:
	PYTHONPATH=$(CURDIR)/src PYTHONUNBUFFERED=1 $(BENCH_GPU_PY) benchmarks/gpu.py --out $(BENCH_GPU_OUT)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
