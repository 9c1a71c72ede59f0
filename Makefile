# Two commands set everything up on a fresh machine:  `make demo`  and  `make test`.
# Each creates .venv, installs the system library open3d needs, installs the project, then runs.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo_out
# torch is installed first at a version with a CPU wheel; the project itself only asks torch>=2.1,
# so users with GPUs keep the CUDA build they have.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup demo test test-fast bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c "import ctypes.util, sys; sys.exit(0 if ctypes.util.find_library('usb-1.0') else 1)" \
	  || (echo "installing libusb-1.0-0 (open3d links it)"; \
	      (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 \
	      || sudo sh -c 'apt-get update -qq && apt-get install -y -qq libusb-1.0-0' >/dev/null 2>&1 \
	      || (echo "could not install libusb-1.0-0: install it with your package manager"; exit 1))
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip >/dev/null 2>&1 || true
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e '.[dev,ray]'
	$(PY) -c "import open3d, spconv.pytorch, nuscenes, webdataset, torch; print('environment ready: torch', torch.__version__)"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m cli.demo --out $(DEMO_DIR)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(DEMO_DIR) .pytest_cache
