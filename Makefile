# Two entry points for a fresh machine (Python >= 3.11): `make run` and `make test`.
# Each creates or refreshes the project's virtual environment in .venv first, with the optional
# compiled plant (numba, extra 'fast': same results, ~1.3x faster lockstep) where it installs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test lint bench clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,fast]' || { \
	  echo "note: the optional numba plant kernel (extra 'fast') did not install here; using pure Python"; \
	  $(PY) -m pip install --quiet -e '.[test]'; }
	touch $(STAMP)

run: $(STAMP)
	$(PY) tools/hil_sim.py $(ARGS)

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

bench: $(STAMP)
	$(PY) -m redpar_hil.cli bench $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
