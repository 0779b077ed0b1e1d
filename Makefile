# The README's commands. Both bootstrap .venv on first use and are no-ops for the install afterwards.
PYTHON ?= python3.11
VENV   ?= .venv
# CPU build of torch by default: installed before the project so that the project's `torch>=2.3`
# is already satisfied. Override on a GPU machine, e.g. `make test TORCH='torch==2.13.0' TORCH_INDEX=...`.
TORCH       ?= torch==2.13.0
TORCH_INDEX ?=
# the suite on every core (at most 4 workers: its multi-process tests start routers and services of
# their own; idle workers take queued tests from busy ones); `make test PYTEST_ARGS=` runs it in one process
PYTEST_ARGS ?= -n auto --maxprocesses 4 --dist worksteal

BIN   := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint install clean bench up

install: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=/path/to/python3.11)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check \
	  $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) "$(TORCH)"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# ruff's checks as pyproject.toml configures them (pyflakes, pycodestyle errors, bugbear, imports, pyupgrade),
# then mypy over the tree ([tool.mypy])
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# the main job: embedded router, learner, actors, demo workers and recorder on this machine
UP_ARGS ?=
up: $(STAMP)
	$(BIN)/hgcr up $(UP_ARGS)

bench: $(STAMP)
	$(BIN)/hgcr bench bus

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
