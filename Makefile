# Every target creates .venv itself: `make demo` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: install test bench chaos demo clean lerobot-env

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench]"
	touch $(BENCH_STAMP)

# LeRobot 0.7.1 in a Python 3.12 venv of its own (.venv-lerobot, ~5.5 GB): the loader the LeRobot export is
# proven with. `make test` makes it too (tests/test_lerobot_export.py); this target only does it ahead.
lerobot-env: $(STAMP)
	$(PY) tests/lerobot_env.py

bench: $(BENCH_STAMP)
	OMP_NUM_THREADS=1 $(PY) -m bench.run

chaos: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m bench.chaos

demo: $(STAMP)
	$(PY) -m serve.demo --out out

clean:
	rm -rf $(VENV) .venv-lerobot out
