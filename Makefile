# Two commands for a new user: `make demo` and `make test`. Each sets itself up on a fresh
# Debian 12 machine and does nothing more than needed when re-run.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
OUT ?= out

.PHONY: demo test lint system-deps venv benchmarks screenshot clean

system-deps:
	@bash scripts/ensure-system-deps.sh all

$(STAMP): pyproject.toml
	@bash scripts/ensure-system-deps.sh venv
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q --upgrade pip
	@$(PY) -m pip install -q -e ".[testing]"
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	@$(VENV)/bin/napari-vlfe demo --out $(OUT)

# lint first: a lint failure fails `make test` and so CI
lint: $(STAMP)
	@$(VENV)/bin/ruff check src tests benchmarks scripts

test: system-deps $(STAMP) lint
	@$(PY) -m pytest -q

benchmarks: $(STAMP)
	@$(PY) -m benchmarks.run_all

screenshot: system-deps $(STAMP)
	@NAPARI_VLFE_SCREENSHOTS=docs/images $(PY) -m pytest -q -p no:cacheprovider tests/widgets/test_workspace.py -k guv_end_to_end

clean:
	rm -rf $(OUT) .pytest_cache
