# retnav: `make demo` runs the main job on small settings, `make test` runs the test suite.
# Both create .venv and install the package (with its dev extra) the first time.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
ARCH := $(shell uname -m)
# Threads per training in the CPU recipe: all cores alone, one each under make -j2.
RECIPE_THREADS ?= $(if $(filter -j%,$(MAKEFLAGS))$(findstring j,$(firstword $(MAKEFLAGS))),1,$(shell nproc))

ifeq ($(ARCH),x86_64)
CONSTRAINTS := -c constraints.txt
else
CONSTRAINTS :=
endif

.PHONY: demo test test-all lint bench clean install browser console cpu-recipe cpu-recipe-open-sky \
	cpu-recipe-intact table1 table1-network

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; set PYTHON=python3.X (>= 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(CONSTRAINTS) -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m retnav.demo

# The suite is single-threaded (tests/conftest.py), so it runs on TEST_WORKERS processes, each
# file on one of them (its module fixtures built once) but the files marked `spread`, test by
# test; the console's real-time checks (marker `serial`) then run alone. Plain `pytest` runs
# everything in one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup -m 'not slow and not serial'
	$(PY) -m pytest -m 'serial and not slow'

test-all: $(STAMP)
	$(PY) -m pytest -m ''

# Debian's Chromium for the console's browser test (the test installs it too when missing).
browser:
	@test -x /usr/bin/chromium || { command -v apt-get >/dev/null && \
		(DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null || \
		 (apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null)); } || \
		echo "warning: could not install chromium; the console's browser test will say so"

# The surgeon's console on http://127.0.0.1:8765 (README); Ctrl-C to quit.
console: $(STAMP)
	$(VENV)/bin/retnav-console

lint: $(STAMP)
	$(VENV)/bin/ruff check retnav tests notebooks
	$(VENV)/bin/lint-imports --no-cache

bench: $(STAMP)
	$(VENV)/bin/retnav-bench all

# The CPU recipe (README): record 16 open-sky eyes / 24 intact eyes x 100 trajectories (light
# pipe pose drawn per eye) plus one held-out eye whose light pipe sits outside the training range,
# build the light-aligned fovea cache with cross-goal samples (open sky: and views at x1, x2
# centred on the tip), train the fovea network for 55 min, export and evaluate, and add the
# int8 graph (predictor.backend=onnx_int8; the float32 one stays the default).
# `make -j2 cpu-recipe` runs the two kinds side by side, one core each.
REC := data/cpu_small/rec
PREP := prepare.input=fovea prepare.image_size=64 'prepare.fovea_factors=[1,2,4,8]' \
	prepare.fovea_align=light prepare.far_stride=2 prepare.cross_goals=1 prepare.progress=false
# The tip's views help the open-sky network and cost the intact one its landings (its depth
# far from the goal, where the geometry step looks, is biased: docs/perception.md).
PREP_OPEN_SKY := $(PREP) 'prepare.fovea_tip_factors=[1,2]'
PREP_INTACT := $(PREP)
cpu-recipe: cpu-recipe-open-sky cpu-recipe-intact

cpu-recipe-open-sky: $(STAMP)
	$(VENV)/bin/retnav-collect eye=open_sky eye.seed=0 collect.num_eyes=16 \
		collect.trajectories_per_eye=100 output_dir=$(REC)
	$(VENV)/bin/retnav-collect eye=open_sky eye.seed=100 collect.num_eyes=1 \
		collect.trajectories_per_eye=100 'eye.light.azimuth_deg=[45.0,55.0]' output_dir=$(REC)
	$(VENV)/bin/retnav-prepare input_dir=$(REC)/open_sky \
		output_dir=data/cpu_small/cache/open_sky $(PREP_OPEN_SKY)
	OMP_NUM_THREADS=$(RECIPE_THREADS) $(VENV)/bin/retnav-train +experiment=cpu_small
	$(VENV)/bin/retnav-quantize artifact=data/runs/cpu_small/artifact

cpu-recipe-intact: $(STAMP)
	$(VENV)/bin/retnav-collect eye=intact eye.seed=0 collect.num_eyes=24 \
		collect.trajectories_per_eye=100 output_dir=$(REC)
	$(VENV)/bin/retnav-collect eye=intact eye.seed=100 collect.num_eyes=1 \
		collect.trajectories_per_eye=100 'eye.light.azimuth_deg=[225.0,235.0]' output_dir=$(REC)
	$(VENV)/bin/retnav-prepare input_dir=$(REC)/intact \
		output_dir=data/cpu_small/cache/intact $(PREP_INTACT)
	OMP_NUM_THREADS=$(RECIPE_THREADS) $(VENV)/bin/retnav-train +experiment=cpu_small_intact
	$(VENV)/bin/retnav-quantize artifact=data/runs/cpu_small_intact/artifact

# The paper's Table I and force studies in simulation (oracle by default; ARTIFACT=... for a net).
# With ARTIFACT, the rows of the eye kind the network was trained on.
table1: $(STAMP)
	$(VENV)/bin/retnav-navigate protocol=all output_dir=data/navigate/all \
		$(if $(ARTIFACT),predictor=network predictor.path=$(ARTIFACT),predictor=oracle)

# The headline: Table I driven by the CPU recipe's networks, each on its kind's held-out eye
# (seed 100, light pipe outside the training range), 20 goals a row. ROWS='[a,b]' runs only
# those rows (default: every row of each kind); BACKEND=onnx_int8 runs the int8 graph.
OS_ART ?= data/runs/cpu_small/artifact
IN_ART ?= data/runs/cpu_small_intact/artifact
ROWS_ARG = $(if $(ROWS),'protocol.rows=$(ROWS)') $(if $(BACKEND),predictor.backend=$(BACKEND))
table1-network: $(STAMP)
	$(VENV)/bin/retnav-navigate protocol=all predictor=network predictor.path=$(OS_ART) \
		eye.seed=100 'eye.light.azimuth_deg=[45.0,55.0]' progress=false $(ROWS_ARG) \
		output_dir=data/navigate/network_open_sky
	$(VENV)/bin/retnav-navigate protocol=all predictor=network predictor.path=$(IN_ART) \
		eye.seed=100 'eye.light.azimuth_deg=[225.0,235.0]' progress=false $(ROWS_ARG) \
		output_dir=data/navigate/network_intact

clean:
	rm -rf $(VENV) build *.egg-info
