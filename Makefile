# mocaplabel — the two commands of the quick start are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint typecheck pytest bench fuzz clean osc-tools

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@echo "compiling the labeler's kernels into numba's cache (once, about 30 s)"
	$(BIN)/python -m mocaplabel.core.labeler.warmup
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/mocaplabel demo --duration 20

test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check src tests bench fuzz
	$(BIN)/ruff format --check src tests bench fuzz

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP) osc-tools
	$(BIN)/pytest -q

# The server's OSC test receives with oscdump (Debian's liblo-tools): installed when missing, as
# root or with passwordless sudo; otherwise that one test is skipped and says why.
osc-tools:
	@command -v oscdump >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; \
	  elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then SUDO="sudo -n"; \
	  else echo "oscdump not found and liblo-tools cannot be installed here (not root, no" \
	    "passwordless sudo): run 'sudo apt-get install liblo-tools' for the OSC test" >&2; exit 0; fi; \
	  echo "installing liblo-tools (oscdump) for the OSC test"; \
	  $$SUDO apt-get install -y -qq liblo-tools >/dev/null 2>&1 \
	    || { $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq liblo-tools; } \
	    || echo "could not install liblo-tools: the OSC test will be skipped" >&2; }

bench: $(STAMP)
	$(BIN)/python -m bench

# Coverage-guided fuzzing (fuzz/README.md): every target in turn for FUZZ_SECONDS each, from the
# committed seeds; crashes are written to fuzz/crashes/ (regression inputs the tests replay) and
# make the target fail. atheris is installed into .venv here only: make test does not need it.
FUZZ_SECONDS ?= 60
FUZZ_TARGETS ?= all
fuzz: $(STAMP)
	@$(BIN)/python -c 'import atheris' 2>/dev/null || { echo "installing atheris into $(VENV)"; \
	  $(BIN)/python -m pip install --quiet 'atheris>=2.3'; }
	$(BIN)/python -m fuzz.run $(FUZZ_TARGETS) --seconds $(FUZZ_SECONDS)

clean:
	rm -rf $(VENV) build dist .mypy_cache .pytest_cache .ruff_cache
