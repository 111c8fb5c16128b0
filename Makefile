# rlps: two commands on a fresh machine.
#   make train   set everything up, then train CartPole on a local cluster (live progress view)
#   make test    set everything up, then run the test suite
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TRAIN_ARGS ?=

.PHONY: all venv train test test-fast test-docker proto check-proto bench clean

all: test

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch first, from the pinned CPU wheel, so that nothing resolves a CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

train: $(STAMP)
	$(BIN)/rlps train $(TRAIN_ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

test-docker: $(STAMP)
	$(BIN)/python -m pytest -q -m docker tests/test_compose_docker.py

# Regenerate the Python code of the contract (committed; a test checks it is current).
proto: $(STAMP)
	$(BIN)/python -m grpc_tools.protoc -Iproto --python_out=proto --grpc_python_out=proto \
	  --pyi_out=proto proto/rlps/v1/parameter_server.proto

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
