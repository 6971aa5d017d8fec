# Two commands for a new user: `make demo` and `make test`. Each sets itself up on a fresh
# Debian 12 machine and does nothing more than needed when re-run.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
OUT ?= out
# test processes (pytest-xdist): one per core of the 2-core reference machine; PYTEST_WORKERS=0 runs
# the suite in this process alone (a debugger, a print, one failing test)
PYTEST_WORKERS ?= 2
PYTEST_PARALLEL := $(if $(filter 0,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadgroup)
# one BLAS/OpenMP thread per test process (and per dask worker it starts): two processes on two cores,
# not four threads spinning on two (numba runs on one thread in the tests too: tests/conftest.py)
TEST_THREADS := OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

.PHONY: demo test test-fast lint mypy-baseline system-deps venv benchmarks screenshot clean

system-deps:
	@bash scripts/ensure-system-deps.sh all

$(STAMP): pyproject.toml setup.py
	@bash scripts/ensure-system-deps.sh venv
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q --upgrade pip
	@$(PY) -m pip install -q -e ".[testing]"
	@# numba's kernels compiled once, at install: a first mask, test or demo then loads them
	@$(VENV)/bin/napari-vlfe warm-up
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	@$(VENV)/bin/napari-vlfe demo --out $(OUT)

# lint first: a lint failure fails `make test` and so CI. The import rules: import-linter's contracts
# (pyproject.toml) over every import, and what modules load when imported (tests/test_import_rules.py);
# mypy's errors checked against mypy-baseline.txt, which may only shrink.
lint: $(STAMP)
	@$(VENV)/bin/ruff check src tests benchmarks scripts setup.py
	@$(VENV)/bin/lint-imports --no-cache > .lint-imports.log || { cat .lint-imports.log; exit 1; }
	@$(PY) -m pytest -q -p no:cacheprovider --no-header tests/test_import_rules.py
	@$(VENV)/bin/mypy --no-error-summary | $(VENV)/bin/mypy-baseline filter --no-colors || { echo "mypy: a new error" \
		"above, or a fixed one still listed in mypy-baseline.txt: fix it, or run 'make mypy-baseline' to record a fix"; exit 1; }

# after fixing mypy errors: record the smaller baseline
mypy-baseline: $(STAMP)
	@$(VENV)/bin/mypy --no-error-summary | $(VENV)/bin/mypy-baseline sync

# the whole suite (what CI runs); test-fast: all but the slow and cluster tests, for development
test: system-deps $(STAMP) lint
	@$(TEST_THREADS) $(PY) -m pytest -q $(PYTEST_PARALLEL)

test-fast: system-deps $(STAMP)
	@$(TEST_THREADS) $(PY) -m pytest -q $(PYTEST_PARALLEL) -m "not slow and not cluster"

benchmarks: $(STAMP)
	@$(PY) -m benchmarks.run_all

screenshot: system-deps $(STAMP)
	@NAPARI_VLFE_SCREENSHOTS=docs/images $(PY) -m pytest -q -p no:cacheprovider tests/widgets/test_workspace.py -k guv_end_to_end

clean:
	rm -rf $(OUT) .pytest_cache
