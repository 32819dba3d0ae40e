# mi-normalmap: the two quick-start commands are `make demo` and `make test`.
# Both (re)create the virtual environment, install the package and make sure Dr.Jit has a
# working libLLVM (see scripts/setup.sh), then do their work.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mi-normalmap-installed
OUT ?= out

.PHONY: setup demo test test-slow bench textures clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh "$(PYTHON)" "$(VENV)"
	touch "$(STAMP)"

# The LLVM probe runs every time (about a second): the machine may have changed under us.
setup: $(STAMP)
	bash scripts/ensure_llvm.sh "$(PY)"

demo: setup
	$(PY) -m mi_normalmap.demo --out "$(OUT)"

test: setup
	$(PY) -m pytest -q -m "not slow"

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) benchmarks/render_speed.py
	$(PY) benchmarks/tangents.py

textures: setup
	$(PY) -m mi_normalmap.maps scenes/textures

clean:
	rm -rf "$(OUT)" .pytest_cache .hypothesis
