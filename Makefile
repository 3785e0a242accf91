# pcflow set-up and jobs. Every target sets itself up first; set-up is idempotent.
#   make demo    set up, then run the end-to-end demo (report in outputs/demo)
#   make test    set up, then run the test suite
#   make test-mujoco3  the MuJoCo-side tests against MuJoCo 3.x, in a second venv
#   make docs    the documentation site with the API reference (outputs/site)
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The MinkowskiEngine wheel takes minutes to build: keep it outside the clone
# so every checkout on this machine reuses it.
WHEEL_CACHE ?= $(HOME)/.cache/pcflow/wheels
DEB_PACKAGES := libosmesa6 libgl1 libegl1 libusb-1.0-0 libgomp1 libopenblas-dev chromium chromium-driver
PYTEST_ARGS ?=

.PHONY: setup system-deps python-deps minkowski test test-mujoco3 docs demo bench lint clean

setup: system-deps python-deps minkowski

system-deps:
	@missing="$$(for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done)"; \
	if [ -n "$$missing" ]; then \
		echo "installing Debian packages: $$missing"; \
		if [ "$$(id -u)" != 0 ]; then echo "need root (or sudo) for apt-get; install: $$missing" >&2; exit 1; fi; \
		apt-get update -qq; \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi

python-deps: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned, so no other package can pull a CUDA build in
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[all,dev]'
	@touch $@

minkowski: python-deps
	bash scripts/build_minkowski.sh $(PY) $(WHEEL_CACHE)

# One OpenMP thread per test worker, and no spin-waiting (MinkowskiEngine's
# short OpenMP regions otherwise burn the other worker's core).
test: setup
	OMP_NUM_THREADS=1 GOMP_SPINCOUNT=0 $(PY) -m pytest -n 2 --timeout=900 $(PYTEST_ARGS)

# The MuJoCo-side tests against MuJoCo 3.x (robosuite 1.5 needs 3.x; .venv has 4.x), in
# a second venv with the sim and robosuite extras (no MinkowskiEngine). The stamp names the
# version, so changing MUJOCO3 reinstalls. docs/install.md, "MuJoCo versions". (tests/planning/test_planning.py
# drives MuJoCo too but needs the data extra: its simulator oracle writes an episode store.)
MUJOCO3 ?= 3.3.7
VENV_MUJOCO3 ?= .venv-mujoco3
MUJOCO3_TESTS ?= tests/sim/test_sim.py tests/test_bad_inputs.py::test_bad_input_raises_a_clear_error tests/sim/test_robosuite.py \
	"tests/test_zoo.py::test_a_shipped_model_keeps_the_promise_of_its_card[robosuite-push64-stage1]"

$(VENV_MUJOCO3)/.installed-mujoco-$(MUJOCO3): pyproject.toml
	@test -x $(VENV_MUJOCO3)/bin/python || $(PYTHON) -m venv $(VENV_MUJOCO3)
	$(VENV_MUJOCO3)/bin/python -m pip install -q --upgrade pip
	# torch first and pinned, so no other package can pull a CUDA build in
	$(VENV_MUJOCO3)/bin/python -m pip install -q torch==2.13.0
	$(VENV_MUJOCO3)/bin/python -m pip install -q -e '.[sim,robosuite,dev]' mujoco==$(MUJOCO3)
	# the episode store (zarr 3, numpy 2) for robosuite collection, in a second step: robosuite 1.5.2's mink
	# pins numpy<2, so pip warns about mink (used only for humanoid IK, never here) instead of refusing
	$(VENV_MUJOCO3)/bin/python -m pip install -q -e '.[data]'
	@rm -f $(VENV_MUJOCO3)/.installed-mujoco-*
	@touch $@

test-mujoco3: system-deps $(VENV_MUJOCO3)/.installed-mujoco-$(MUJOCO3)
	OMP_NUM_THREADS=1 GOMP_SPINCOUNT=0 $(VENV_MUJOCO3)/bin/python -m pytest --timeout=900 $(MUJOCO3_TESTS) $(PYTEST_ARGS)

# The documentation site (docs/ + the API reference from the docstrings) in outputs/site; strict, so a
# broken reference (a renamed module, a missing page) fails the build.
docs: python-deps
	$(VENV)/bin/mkdocs build -q

demo: setup
	$(VENV)/bin/pcflow demo

# Every benchmark, each printing its figures beside a reference run (docs/benchmarks.md).
bench: setup
	GOMP_SPINCOUNT=0 $(PY) benchmarks/geometry.py  # all cores: its kernels are threaded
	for script in backbones world_model data training planning flow_estimation dream zoo; do \
		OMP_NUM_THREADS=1 GOMP_SPINCOUNT=0 $(PY) benchmarks/$$script.py; \
	done

lint: python-deps
	$(VENV)/bin/ruff check pcflow backbones viz tests benchmarks

clean:
	rm -rf $(VENV) outputs .pytest_cache
