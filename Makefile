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

test: install
	$(BIN)/python -m pytest tests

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
