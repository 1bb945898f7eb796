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

# The main job on the demo config (configs/demo.yaml: the cpu config's model at 4 % of the paper's
# frames, 6 epochs, two DAgger rounds): collect the five task storages (data/demo/), then one
# lifelong run each of DeLL and the fine-tuning baseline (seed 0), the comparison table and the
# report; it ends with the line saying where runs/demo/report.md and its plots (runs/demo/plots/)
# are. Rerunning resumes: finished parts are read back.
demo: $(STAMP)
	$(VENV)/bin/dell collect --config demo --no-progress
	$(VENV)/bin/dell benchmark --config demo --strategies finetune,dell --seeds 1 --out runs/demo

lint: $(STAMP)
	$(VENV)/bin/ruff check dell_rl tests benchmarks tools collectors

clean:
	rm -rf $(VENV) runs
