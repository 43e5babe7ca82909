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

# setuptools announces every editable install of a package-dir layout ("Editable installation.
# Please be careful with folders ..."): information, not a problem, so it is filtered by its
# message; other warnings and every error still print. Then the numba IMU propagator and DA4AD's
# level loop are compiled once into their caches (fusion/__pycache__, visual_meas/__pycache__), so
# the first replay does not compile them (a no-op without numba: the fallbacks need no compiling).
$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip install -q -c constraints.txt -e ".[test,fleet]"
	$(BIN)/python -c "from da4ad.fusion.propagator import warm_up; warm_up()"
	$(BIN)/python -c "from da4ad.visual_meas.matching import warm_up; warm_up()"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/da4ad demo

test: $(STAMP)
	$(BIN)/python tools/typecheck.py
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) build *.egg-info
