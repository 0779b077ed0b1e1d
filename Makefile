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

# a current pip resolves the ~100 packages in a third of the time Python 3.11's bundled pip takes
# (`make install` 1:42 → 1:21 here); byte-code stays compiled at install, since with
# PYTHONDONTWRITEBYTECODE set (as here) a process would otherwise compile every module it imports, each time;
# for the same reason the project's own modules (an editable install, which pip leaves as source) are
# compiled once after it (a module edited later is compiled in memory, as without the step)
PIP_FLAGS ?= --quiet --disable-pip-version-check

BIN   := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-deploy lint install clean bench up

install: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=/path/to/python3.11)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install $(PIP_FLAGS) --upgrade 'pip>=25'
	$(BIN)/python -m pip install $(PIP_FLAGS) $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) "$(TORCH)"
	$(BIN)/python -m pip install $(PIP_FLAGS) -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 common services >/dev/null
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# compose.yaml in real containers (tests/deploy), on Docker Engine with Docker Compose v2 (DEPLOY_ENGINE=docker,
# what users run) or podman with podman-compose (DEPLOY_ENGINE=podman): what is missing is installed (Debian's
# packages, PyPI; deploy/docker/setup.sh for Docker), the Debian base and the project's image are built with
# podman (cached while the machine keeps its images: 3-4 min after a code edit; docs/deploy.md has both
# times) and loaded into Docker, then the stack runs as a user runs it (about 15 min). Root, and network
# to Debian's and PyPI's mirrors.
DEPLOY_OUT ?= deploy-out
DEPLOY_ENGINE ?= docker
test-deploy: $(STAMP)
	@command -v podman >/dev/null 2>&1 && command -v runc >/dev/null 2>&1 && command -v debootstrap >/dev/null 2>&1 && command -v tc >/dev/null 2>&1 \
	  || { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q podman runc debootstrap \
	       containernetworking-plugins iptables iproute2; } >/dev/null
	test $(DEPLOY_ENGINE) != podman || test -x $(BIN)/podman-compose || $(BIN)/python -m pip install --quiet --disable-pip-version-check 'podman-compose==1.6.0'
	test $(DEPLOY_ENGINE) != docker || PYTHON=$(BIN)/python deploy/docker/setup.sh
	$(BIN)/python deploy/podman/images.py $(if $(filter docker,$(DEPLOY_ENGINE)),--docker) | tee $(DEPLOY_OUT).build.json
	PATH=$(abspath $(BIN)):$$PATH HGCR_TEST_DEPLOY=1 HGCR_DEPLOY_ENGINE=$(DEPLOY_ENGINE) HGCR_DEPLOY_OUT=$(DEPLOY_OUT) \
	  $(BIN)/python -m pytest -p no:cacheprovider -v tests/deploy && cat $(DEPLOY_OUT)/*.json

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
