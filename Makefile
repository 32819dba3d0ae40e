# mi-normalmap: the two quick-start commands are `make demo` and `make test`.
# Both (re)create the virtual environment, install the package and make sure Dr.Jit has a
# working libLLVM (see scripts/setup.sh), then do their work.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
MI := $(VENV)/bin/mi-normalmap
STAMP := $(VENV)/.mi-normalmap-installed
OUT ?= out

.PHONY: setup demo test test-slow bench textures meshes pictures clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh "$(PYTHON)" "$(VENV)"
	touch "$(STAMP)"

# The LLVM probe runs every time (about a second): the machine may have changed under us.
# So does the check of the kernels built ahead of time (rebuilt when their sources changed;
# a failed build leaves Numba's JIT in use, with a warning: see mi_normalmap/_aot.py).
# The bytecode too: an editable install never gets it from pip, and with
# $PYTHONDONTWRITEBYTECODE set every command would compile the package's sources again
# (~0.1 s a process; docs/tangents.md "The command line").
setup: $(STAMP)
	$(PY) -m compileall -q mi_normalmap
	bash scripts/ensure_llvm.sh "$(PY)"
	$(PY) scripts/build_kernels.py || echo "mi-normalmap setup: kernels not built ahead of time; Numba's JIT will be used" >&2

demo: setup
	$(MI) demo --out "$(OUT)"

test: setup
	$(PY) -m pytest -q -m "not slow"

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) benchmarks/render_speed.py
	$(PY) benchmarks/tangents.py

textures: setup
	$(MI) textures scenes/textures

meshes: setup
	$(MI) meshes scenes/meshes
	$(MI) sample-model scenes/models

pictures: setup
	$(PY) tools/make_pictures.py docs/img
	$(PY) tools/make_plugin_docs.py

clean:
	rm -rf "$(OUT)" .pytest_cache .hypothesis
