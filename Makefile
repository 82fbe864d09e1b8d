# Every target creates .venv on first use; nothing relies on packages installed by hand.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python bench/benchmark.py --views 4 --no-variants --png --out out/demo

# test workers: one per core of the 2-core machines (each worker holds its own build cache)
JOBS ?= 2

test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(JOBS) --dist loadfile tests

clean:
	rm -rf $(VENV) out
