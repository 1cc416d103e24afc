# Every target sets up what it needs itself: `make demo` and `make test` work on a bare Debian machine.
#   system packages  gcc and Python's headers (learn/discrete_point.c), and the tools the tests drive as a person
#                    would (apt-get when root; else one line saying what to run)
#   .venv            Python and the pinned packages (pyproject.toml); torch==2.13.0 from this machine's disk
#   .venv/viewer     Foxglove Studio's published build (npm), whose JSON-schema parser the tests run on our schemas
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
BENCH_STAMP  := $(VENV)/.installed-bench
VIEWER_DIR   := $(VENV)/viewer
VIEWER_STAMP := $(VIEWER_DIR)/.installed
VIEWER_NPM   := @foxglove/studio-base@1.48.0

# Debian package:what shows it is there (a command, or a file for a library)
DEMO_TOOLS := python3-venv:python-venv gcc:gcc python3-dev:python-headers
TEST_TOOLS := $(DEMO_TOOLS) tmux:tmux xvfb:Xvfb xdotool:xdotool imagemagick:import \
              libgl1-mesa-dri:/usr/lib/*/dri/swrast_dri.so nodejs:node npm:npm


.PHONY: install test bench chaos demo clean system-test system-demo lerobot-env

install: system-demo $(STAMP)

# Installs the missing packages when root (apt-get), else says in one line what to install and stops.
define system_packages
	@missing=""; \
	for pair in $(1); do \
	    pkg=$${pair%%:*}; probe=$${pair#*:}; \
	    case "$$probe" in \
	        python-venv) $(PYTHON) -c "import ensurepip, venv" >/dev/null 2>&1 || missing="$$missing $$pkg" ;; \
	        python-headers) $(PYTHON) -c "import os, sysconfig; assert os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h'))" >/dev/null 2>&1 || missing="$$missing $$pkg" ;; \
	        /*) ls $$probe >/dev/null 2>&1 || missing="$$missing $$pkg" ;; \
	        *) command -v "$$probe" >/dev/null 2>&1 || missing="$$missing $$pkg" ;; \
	    esac; \
	done; \
	if [ -n "$$missing" ]; then \
	    if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	        echo "make: installing system packages:$$missing"; \
	        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null \
	            || { echo "make: apt-get install$$missing failed"; exit 1; }; \
	    else \
	        echo "make: missing system packages:$$missing; install them with: sudo apt-get install -y$$missing"; \
	        exit 1; \
	    fi; \
	fi
endef

system-demo:
	$(call system_packages,$(DEMO_TOOLS))

system-test:
	$(call system_packages,$(TEST_TOOLS))

$(STAMP): pyproject.toml setup.py learn/discrete_point.c
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[test]"
	@# our modules' bytecode now: where PYTHONDONTWRITEBYTECODE is set (many containers) each command would
	@# compile them again (0.1 s of a 2 s `learn fit`)
	$(PY) -m compileall -q sim collect learn serve bench >/dev/null
	touch $(STAMP)

# Foxglove Studio's own parser of the JSON schemas a channel advertises, as published on npm (only the
# webpack chunk that holds it is kept, 170 kB of the 36 MB package); tests/test_viewer.py runs it with node
$(VIEWER_STAMP):
	@echo "make: fetching $(VIEWER_NPM) (Foxglove Studio's JSON-schema parser, for the tests)"
	rm -rf $(VIEWER_DIR) && mkdir -p $(VIEWER_DIR)
	cd $(VIEWER_DIR) && npm pack --silent $(VIEWER_NPM) >/dev/null && \
	    tar -xzf *.tgz --wildcards 'package/assets/[0-9]*.js' && rm -f *.tgz && \
	    grep -L "function parseJsonSchema(" package/assets/*.js | xargs rm -f
	touch $(VIEWER_STAMP)

test: system-test $(STAMP) $(VIEWER_STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench]"
	touch $(BENCH_STAMP)

# LeRobot 0.7.1 in a Python 3.12 venv of its own (.venv-lerobot, ~5.5 GB): the loader the LeRobot export is
# proven with. `make test` makes it too (tests/test_lerobot_export.py); this target only does it ahead.
lerobot-env: $(STAMP)
	$(PY) tests/lerobot_env.py

bench: system-test $(BENCH_STAMP)
	OMP_NUM_THREADS=1 $(PY) -m bench.run

chaos: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m bench.chaos

demo: system-demo $(STAMP)
	$(PY) -m serve.demo --out out

clean:
	rm -rf $(VENV) .venv-lerobot out
