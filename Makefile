PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
SINGER  := $(BIN)/singer
STAMP   := $(VENV)/.installed
LOCK    := requirements.lock

.PHONY: install lock run study publish readme test bench status lineage report clean

install: $(STAMP)

# Installs exactly the files requirements.lock names (each checked against its sha256), so every
# machine gets the same numpy, numba, pyarrow, OMPL...; re-installs only when pyproject.toml or
# the lock changes, so `make install` is idempotent and cheap.
$(STAMP): pyproject.toml $(LOCK)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# First, alone: the locked pip, the locked setuptools (every build below uses it, not whatever
	# an isolated build env would fetch) and torch, whose hash is the CPU wheel on disk, in before
	# anything can pull a CUDA build.
	grep -E '^(pip|setuptools|torch)==' $(LOCK) > $(VENV)/lock-first.txt
	$(BIN)/pip install --quiet --require-hashes --no-deps -r $(VENV)/lock-first.txt
	$(BIN)/pip install --quiet --require-hashes --no-build-isolation -r $(LOCK)
	# The lock holds singer's whole closure, so singer itself brings nothing.
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# Re-resolves pyproject.toml into requirements.lock, keeping the locked versions that still fit;
# `make lock UPGRADE=1` moves everything to the newest versions that fit.
lock:
	$(PY) tools/lock.py $(if $(UPGRADE),--upgrade)

run: install
	$(SINGER) run

# Seeds 0, 1, 2 of the default pipeline in one store, then paired statistics (conf/study/default.yaml).
study: install
	$(SINGER) study default

# The default study published into the repository (docs/results/default, with its provenance),
# and the README's results table copied from it.
publish: install
	$(SINGER) study default --publish docs/results/default
	$(MAKE) readme

readme: install
	$(BIN)/python tools/readme_results.py

# Two workers: the heavy end-to-end tests are mostly single-threaded Python; tests sharing a
# run fixture stay on one worker (tests/conftest.py). TEST_WORKERS=0 runs them in one process.
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest tests -n $(TEST_WORKERS) --dist loadgroup

# Every benchmark -> bench/results/<cpu-kind>/<topic>.json, then docs/measurements.md regenerated
# from them (`python -m bench TOPIC` reruns one topic and refreshes the document too).
bench: install
	$(BIN)/python -m bench

status: install
	$(SINGER) status

lineage: install
	$(SINGER) lineage report

report: install
	$(SINGER) run report

clean:
	rm -rf artifacts reports bench/results/*.json
