PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
SINGER  := $(BIN)/singer
STAMP   := $(VENV)/.installed

.PHONY: install run study test bench status lineage report clean

install: $(STAMP)

# Re-installs only when pyproject.toml changes, so `make install` is idempotent and cheap.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned: the CPU wheel on disk, before anything can pull a CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

run: install
	$(SINGER) run

# Seeds 0, 1, 2 of the default pipeline in one store, then paired statistics (conf/study/default.yaml).
study: install
	$(SINGER) study default

# Two workers: the heavy end-to-end tests are mostly single-threaded Python; tests sharing a
# run fixture stay on one worker (tests/conftest.py). TEST_WORKERS=0 runs them in one process.
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest tests -n $(TEST_WORKERS) --dist loadgroup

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
