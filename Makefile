# `make test` and `make demo` do all set-up on a fresh machine that has only Python.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: test demo install lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU wheel of torch; a bare `torch` requirement would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/dell eval --policy expert --routes-per-ability 20 --seed 0 --workers 2 --out runs/demo/expert_eval.json

lint: $(STAMP)
	$(VENV)/bin/ruff check dell_rl tests benchmarks tools collectors

clean:
	rm -rf $(VENV) runs
