# Set-up and everyday commands. Only Python >= 3.11 and make are needed: `make install`
# creates .venv, installs the project with its test, plot, cluster (Dask) and fieldbus (CANopen)
# extras, and compiles every numba kernel into its cache (experiments/precompile.py), so that the
# first run starts at once.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install demo test test-fast bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,plot,cluster,fieldbus]'
	$(BIN)/python -m experiments.precompile
	@touch $(STAMP)

demo: install
	$(BIN)/spm demo

# everything: the deterministic part on both cores, then the real-time tests one at a time
# (they start the servo, the dynamics server, a Dask cluster: in parallel they would spoil each other)
test: install
	$(BIN)/python -m pytest -q -n 2 --dist loadfile tests/unit
	$(BIN)/python -m pytest -q tests/system

# the deterministic part (tests/unit): no real-time processes, under 2 minutes
test-fast: install
	$(BIN)/python -m pytest -q -n 2 --dist loadfile tests/unit

bench: install
	$(BIN)/spm bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis runs
