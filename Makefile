# retnav: `make demo` runs the main job on small settings, `make test` runs the test suite.
# Both create .venv and install the package (with its dev extra) the first time.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
ARCH := $(shell uname -m)

ifeq ($(ARCH),x86_64)
CONSTRAINTS := -c constraints.txt
else
CONSTRAINTS :=
endif

.PHONY: demo test test-all lint bench clean install cpu-recipe table1

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; set PYTHON=python3.X (>= 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(CONSTRAINTS) -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m retnav.demo

test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	$(PY) -m pytest

test-all: $(STAMP)
	$(PY) -m pytest -m ''

lint: $(STAMP)
	$(VENV)/bin/ruff check retnav tests
	$(VENV)/bin/lint-imports --no-cache

bench: $(STAMP)
	$(VENV)/bin/retnav-bench all

# The CPU recipe (README): record 8 open-sky eyes x 120 trajectories, train, export, evaluate.
cpu-recipe: $(STAMP)
	$(VENV)/bin/retnav-collect eye=open_sky eye.seed=0 collect.num_eyes=8 \
		collect.trajectories_per_eye=120 output_dir=data/cpu_small stage=all
	$(VENV)/bin/retnav-train +experiment=cpu_small

# The paper's Table I and force studies in simulation (oracle by default; ARTIFACT=... for a net).
table1: $(STAMP)
	$(VENV)/bin/retnav-navigate protocol=all output_dir=data/navigate/all \
		$(if $(ARTIFACT),predictor=network predictor.path=$(ARTIFACT),predictor=oracle)

clean:
	rm -rf $(VENV) build *.egg-info
