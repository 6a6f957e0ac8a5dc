# Two entry points for a fresh machine (Python >= 3.11): `make run` and `make test`.
# Each creates or refreshes the project's virtual environment in .venv first, from the committed lock
# (requirements/lock.txt: every package at the exact version and hash the suite passes with). Where the
# optional numba (extra 'fast': the plant and the firmware model's kinematics compiled, same bits) has
# no wheel, the same lock without numba/llvmlite (requirements/lock-pure.txt) is installed instead.
# `make lock` refreshes both lock files on purpose from pyproject.toml's ranges.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
LOCK      := requirements/lock.txt
LOCK_PURE := requirements/lock-pure.txt
UV_COMPILE = $(PY) -m uv pip compile pyproject.toml requirements/build.in --all-extras --universal \
	--generate-hashes --python-version 3.11 --no-header --custom-compile-command "make lock" --quiet

.PHONY: run test lint bench lock clean firmware pil

$(STAMP): pyproject.toml Makefile $(LOCK) $(LOCK_PURE)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade 'pip>=24'
	$(PY) -m pip install --quiet --require-hashes --no-deps -r $(LOCK) || { \
	  echo "note: the optional numba plant kernel (extra 'fast') did not install here; using pure Python"; \
	  $(PY) -m pip uninstall --quiet --yes numba llvmlite 2>/dev/null; \
	  $(PY) -m pip install --quiet --require-hashes --no-deps -r $(LOCK_PURE); }
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

run: $(STAMP)
	$(PY) tools/hil_sim.py $(ARGS)

# Property tests draw the same examples everywhere; HYPOTHESIS=explore draws at random instead
# (tests/conftest.py), e.g. make test HYPOTHESIS=explore PYTEST_ARGS="tests/test_gpc.py --hypothesis-seed=7"
HYPOTHESIS ?= $(REDPAR_HIL_HYPOTHESIS)

test: $(STAMP)
	$(PY) -m ruff check .
	REDPAR_HIL_HYPOTHESIS=$(HYPOTHESIS) $(PY) -m pytest -q $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

# The C firmware's host build (cffi, firmware/build_ffi.py) again, after editing firmware/: the install
# builds it once where a C compiler exists; the binding refuses a build of other sources.
firmware: $(STAMP)
	$(PY) firmware/build_ffi.py

# Processor-in-the-loop: the C firmware cross-compiled for a Cortex-M4F (arm-none-eabi-gcc -Werror) and
# run under QEMU (mps2-an386) on each law's recorded reference run, its frames compared with the model's
# (apt: gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm; docs/FIRMWARE.md).
pil: $(STAMP)
	$(PY) -m redpar_hil.cli pil $(ARGS)

bench: $(STAMP)
	$(PY) -m redpar_hil.cli bench $(ARGS)

# Refresh the lock on purpose (newest releases within pyproject.toml's ranges), then `make test`.
lock:
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet uv
	$(UV_COMPILE) -o $(LOCK)
	$(UV_COMPILE) --constraint $(LOCK) --no-emit-package numba --no-emit-package llvmlite -o $(LOCK_PURE)

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
