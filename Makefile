# Two commands set everything up on a fresh machine:  `make demo`  and  `make test`.
# Each creates .venv, installs the system library open3d needs, installs the project, then runs.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo_out
# torch is installed first, by `pip install "$(TORCH_SPEC)"`: whichever build of that version the
# index serves for the platform (PyPI's Linux x86_64 wheel is a CUDA build). The project itself only
# asks torch>=2.1: TORCH_SPEC='torch>=2.1' keeps a torch already installed, or name another version.
TORCH_SPEC ?= torch==2.13.0
# spconv and torchvision have CPU and CUDA builds: cli/wheels.py picks them from torch.version.cuda,
# torch.version.hip and the GPU, and prints the choice and its reason (CUDA 12.7+, 13.x, ROCm and GPUs
# newer than spconv's kernels get spconv-triton, with spconv's CPU build beside it for CPU tensors).
# Overrides: SPCONV=cpu|triton|spconv-cu118|spconv-cu120|spconv-cu121|spconv-cu124|spconv-cu126,
# TORCHVISION=auto|yes|no (auto: only beside a CUDA torch). After changing one: rm -f .venv/.installed
SPCONV ?=
TORCHVISION ?= auto
WHEELS := SPCONV="$(SPCONV)" TORCHVISION="$(TORCHVISION)" $(PY) -m cli.wheels

.PHONY: setup demo test test-fast bench bench-learning gpu-check lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml cli/wheels.py
	@$(PYTHON) -c "import ctypes.util, sys; sys.exit(0 if ctypes.util.find_library('usb-1.0') else 1)" \
	  || (echo "installing libusb-1.0-0 (open3d links it)"; \
	      (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 \
	      || sudo sh -c 'apt-get update -qq && apt-get install -y -qq libusb-1.0-0' >/dev/null 2>&1 \
	      || (echo "could not install libusb-1.0-0: install it with your package manager"; exit 1))
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip >/dev/null 2>&1 || true
	$(PIP) install -q "$(TORCH_SPEC)"
	@extra=$$($(WHEELS) extra) && old=$$($(WHEELS) conflicts) || exit 1; \
	  if [ -n "$$old" ]; then $(PIP) uninstall -q -y $$old || exit 1; fi; \
	  echo "$(PIP) install -q -e '.[dev,ray,$$extra]'"; $(PIP) install -q -e ".[dev,ray,$$extra]"
	@tv=$$($(WHEELS) torchvision) || exit 1; \
	  if [ -n "$$tv" ]; then echo "$(PIP) install -q --no-deps '$$tv'"; $(PIP) install -q --no-deps "$$tv" \
	    || echo "torchvision could not be installed: the backbone keeps its plain deformable convolution"; fi
	$(WHEELS) check
	$(PY) -c "import open3d, nuscenes, webdataset, torch; from model.nn.spconv_compat import spconv; \
	  print('environment ready: torch', torch.__version__, '- sparse convolution:', spconv)"
	touch $(STAMP)

# The main job end to end on the embedded synthetic world; every step is a user-facing command.
# tiny starts on the training labels' prior and was above it in occupancy IoU after 50-100 steps
# on the learning benchmark (README); the evaluation prints the input-free baselines (fitted on the
# train split) under the model's rows.
DEMO_STEPS ?= 150
DATA := $(VENV)/bin/gaussianad-data
demo: $(STAMP)
	rm -rf $(DEMO_DIR)
	@echo "== 1/7 synthetic nuScenes-format world"
	$(DATA) synth --out $(DEMO_DIR)/dataroot --scenes 3 --samples 8
	@echo "== 2/7 occupancy and the other labels, scored against the analytic truth"
	$(DATA) build-occ --dataroot $(DEMO_DIR)/dataroot --version v1.0-synth --out $(DEMO_DIR)/labels
	$(DATA) score --labels $(DEMO_DIR)/labels --truth $(DEMO_DIR)/dataroot/truth
	@echo "== 3/7 webdataset shards, verified"
	$(DATA) shard --dataroot $(DEMO_DIR)/dataroot --version v1.0-synth --labels $(DEMO_DIR)/labels --out $(DEMO_DIR)/shards --split train --no-progress
	$(DATA) shard --dataroot $(DEMO_DIR)/dataroot --version v1.0-synth --labels $(DEMO_DIR)/labels --out $(DEMO_DIR)/shards --split val --no-progress
	$(DATA) verify $(DEMO_DIR)/shards
	$(DATA) inspect $(DEMO_DIR)/shards
	@echo "== 4/7 train the tiny GaussianAD model ($(DEMO_STEPS) steps)"
	$(VENV)/bin/gaussianad-train --manifest $(DEMO_DIR)/shards --split train --config tiny --steps $(DEMO_STEPS) --out $(DEMO_DIR)/run
	@echo "== 5/7 evaluate on the val split, beside the baselines fitted on the train split"
	$(VENV)/bin/gaussianad-eval --checkpoint $(DEMO_DIR)/run/checkpoints/last.pt --manifest $(DEMO_DIR)/shards --split val --dataroot $(DEMO_DIR)/dataroot --out $(DEMO_DIR)/metrics.json --render 2
	@echo "== 6/7 pictures of one labelled sample"
	$(DATA) show --shards $(DEMO_DIR)/shards --index 3 --out $(DEMO_DIR)/pictures
	@echo "== 7/7 done: pictures are in $(DEMO_DIR)/pictures and $(DEMO_DIR)/eval_pictures"

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# The quick benchmarks (minutes); the learning curve (bench-learning, ~40 min on 2 cores) and the GPU
# check (gpu-check) run on their own.
SLOW_BENCH := bench/learning.py bench/gpu.py
bench: $(STAMP)
	@for b in bench/[!_]*.py; do case " $(SLOW_BENCH) " in *" $$b "*) continue;; esac; \
	  echo "== $$b"; $(PY) $$b || exit 1; done

LEARNING_ARGS ?= --seed 3 --steps 150,300,600
bench-learning: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) bench/learning.py $(LEARNING_ARGS)

# On a GPU machine: CUDA against CPU on the same inputs, the paper preset at batch 1 and 2, tiny training
# from shards, DDP over NCCL; JSON lines to stdout and bench_out/gpu-check.jsonl. Without CUDA it says
# so and runs the CPU parts that fit a small machine.
GPU_CHECK_ARGS ?=
gpu-check: $(STAMP)
	$(WHEELS) check
	$(PY) bench/gpu.py --out bench_out/gpu-check.jsonl $(GPU_CHECK_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(DEMO_DIR) .pytest_cache
