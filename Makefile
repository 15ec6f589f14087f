# ihmpc — the two commands a user runs first: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: test lint demo bench wheel clean arm-check

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# setup.py and the C source too: an edit of the compiled kernels (mpc/_kernels.c) rebuilds them.
$(STAMP): pyproject.toml setup.py mpc/_kernels.c | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test,plot]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# A lockstep loopback flight of the paper's Fig. 4 manoeuvre: summary on stdout, logs in
# out/demo, the figure in out/setpoint_shift.png (docs/flights.md).
demo: $(STAMP)
	$(BIN)/ihmpc fly --scenario setpoint_shift --lockstep --log-dir out/demo \
		--json out/demo/summary.json --plot out/setpoint_shift.png

bench: $(STAMP)
	$(BIN)/ihmpc bench mpc

# The wheel (packages and the shipped configs), offline with the venv's setuptools, in build/dist.
wheel: $(STAMP)
	$(BIN)/python -m pip wheel --quiet --no-deps --no-build-isolation -w build/dist .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# Install and run ihmpc in an emulated Debian bookworm root (qemu-user; as root): the tests,
# the bench, a lockstep flight and, on armhf, callgrind's instruction counts (docs/arm.md).
# Cached in .cache/arm/$(ARCH); not part of `make test`.
ARCH ?= armhf
arm-check:
	bash arm/check.sh $(ARCH)
