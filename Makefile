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

.PHONY: demo test test-all lint bench clean install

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
	$(PY) -m pytest

test-all: $(STAMP)
	$(PY) -m pytest -m ''

lint: $(STAMP)
	$(VENV)/bin/ruff check retnav tests

bench: $(STAMP)
	$(VENV)/bin/retnav-bench all

clean:
	rm -rf $(VENV) build *.egg-info
