# make demo   - run the whole pipeline on the simulated Vicra and the bundled femur
# make test   - lint, type-check and run the test suite
# make bench  - run the benchmarks and write BENCHMARKS.md
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint typecheck venv clean peers

$(STAMP): pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/navdemo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

peers:
	bash tools/build-igtl-peers.sh $(CURDIR)/.peers

test: $(STAMP) peers lint typecheck
	IGTL_PEERS=$(CURDIR)/.peers $(PY) -m pytest

bench: $(STAMP) peers
	IGTL_PEERS=$(CURDIR)/.peers $(PY) -m bench

clean:
	rm -rf $(VENV) .peers .pytest_cache .mypy_cache
