# rlps: two commands on a fresh machine.
#   make train   set everything up, then train CartPole on a local cluster (live progress view)
#   make test    set everything up, then run the test suite
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TRAIN_ARGS ?=

.PHONY: all venv system-packages train test test-docker test-netns test-deploy proto docs bench images report clean

all: test

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch first, from the pinned CPU wheel, so that nothing resolves a CUDA build.
# The dev extra pulls in the worker and experiments extras: everything the tests,
# `rlps train` and the reports use. (A server alone needs only `pip install .`.)
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# Debian packages the container tests use (the Docker engine, debootstrap for a base
# image where none can be pulled, Prometheus and promtool). Only as root and only when
# missing; without the package index the docker test says so and is skipped.
SYSTEM_STAMP := $(VENV)/.system-packages
$(SYSTEM_STAMP): | $(BIN)/python
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	   ! (command -v dockerd && command -v debootstrap && command -v promtool) >/dev/null; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	     docker.io docker-compose debootstrap prometheus iproute2 >/dev/null) \
	  || echo "Debian packages unavailable: the docker test will be skipped"; fi
	touch $(SYSTEM_STAMP)

system-packages: $(SYSTEM_STAMP)

train: $(STAMP)
	$(BIN)/rlps train $(TRAIN_ARGS)

# Lint first (pyflakes and import order on the package, seconds; types of the client and the
# server, [tool.mypy] in pyproject.toml), then the tests.
LINTED := proto/rlps server cli worker experiments
test: $(STAMP) $(SYSTEM_STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/mypy
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# Subsets of `make test`:
test-docker: $(STAMP)
	$(BIN)/python -m pytest -q -m docker tests/test_compose_docker.py
test-netns: $(STAMP)
	$(BIN)/python -m pytest -q -m netns tests/test_netns.py
test-deploy: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_manifests.py tests/test_packaging.py

# Regenerate the Python code of the contract (committed; a test checks it is current).
proto: $(STAMP)
	$(BIN)/python -m grpc_tools.protoc -Iproto --python_out=proto --grpc_python_out=proto \
	  --pyi_out=proto proto/rlps/v1/parameter_server.proto

# Regenerate docs/reference.md, every flag and metric (committed; a test checks it is current).
docs: $(STAMP)
	$(BIN)/python -m rlps.cli.reference > docs/reference.md

bench: $(STAMP)
	$(BIN)/pip install --quiet -e '.[bench]'
	$(BIN)/python bench/bench_round.py
	$(BIN)/python bench/bench_server.py
	$(BIN)/python bench/bench_control.py
	$(BIN)/python bench/bench_worker.py --learn --seeds 1 2 3 4 5 --budget 90
	$(BIN)/python bench/bench_solve.py

# Regenerate docs/results/<preset>/ (REPORT.md and its figures) from every experiment folder
# docs/results/data/<preset>/ in the repository: the round logs alone, nothing else needed.
report: $(STAMP)
	@set -e; found=0; \
	for d in docs/results/data/*/; do \
	  [ -f "$$d/experiment.json" ] || continue; found=1; p=$$(basename "$$d"); \
	  echo "rlps report $${d%/} --out docs/results/$$p"; \
	  $(BIN)/rlps report "$${d%/}" --out "docs/results/$$p"; \
	done; \
	[ $$found = 1 ] || echo "no experiment folder under docs/results/data/"

# The two role images (deploy/Dockerfile), with a Docker engine and its registry at hand.
images:
	docker build -f deploy/Dockerfile --target server -t rlps-server .
	docker build -f deploy/Dockerfile --target worker -t rlps-worker .

clean:
	rm -rf $(VENV) build *.egg-info
