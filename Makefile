# Set-up and everyday commands. Only Python >= 3.11 and make are needed: `make install`
# creates .venv and installs the project with its test, plot and fieldbus extras.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install demo test test-fast bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,plot,fieldbus]'
	@touch $(STAMP)

demo: install
	$(BIN)/spm demo

test: install
	$(BIN)/python -m pytest -q

# the deterministic part (tests/unit): no real-time processes, under 2 minutes
test-fast: install
	$(BIN)/python -m pytest -q tests/unit

bench: install
	$(BIN)/spm bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis runs
