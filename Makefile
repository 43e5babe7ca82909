# The two commands of the README. Each creates .venv when missing and installs the package
# with the pinned versions in constraints.txt (torch==2.13.0 CPU build among them), with
# the test and fleet extras (Ray: the da4ad batch tests run on it too).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=24" "setuptools>=68" wheel

$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test,fleet]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/da4ad demo

test: $(STAMP)
	$(BIN)/python tools/typecheck.py
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) build *.egg-info
