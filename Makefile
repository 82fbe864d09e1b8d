# Every target creates .venv on first use; nothing relies on packages installed by hand.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test report clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python bench/benchmark.py --views 4 --no-variants --png --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

# the report's plots need matplotlib (the "report" extra): the well-kept plotting library
REPORT_STAMP := $(VENV)/.installed-report
$(REPORT_STAMP): $(STAMP)
	$(BIN)/pip install -q -e '.[test,report]'
	touch $(REPORT_STAMP)

# make report REPORT_ARGS=--quick for the CI-sized preset (full: about 15 minutes on 2 cores)
report: $(REPORT_STAMP)
	$(BIN)/python bench/report.py $(REPORT_ARGS) --out out/report

clean:
	rm -rf $(VENV) out
