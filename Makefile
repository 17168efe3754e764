# Every target sets itself up: a fresh machine needs only `make all` or `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
ULAP := $(VENV)/bin/ulap
STAMP := $(VENV)/.installed
MANIFEST ?= default
ARGS ?=
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

STAGES := base collect audit encode train evaluate replay plan costs figures claims report variants

.PHONY: all smoke ablations latency act learned mt50 run test bench status verify clean setup chromium $(STAGES)

all: $(STAMP)
	$(ULAP) run --manifest default $(ARGS)

smoke: $(STAMP)
	$(ULAP) run --manifest smoke $(ARGS)

# Paper App. "Ablation studies" at laptop scale, the 10/30/120-epoch training-budget sweep included
# (manifests/ablations.toml; README has its time): the base report plus every variant's evaluate chain
# and the comparison (reports/ablations/variants.html).
# `$(ULAP) run --manifest ablations` also builds each variant's own replay/plan/costs/figures/report.
ablations: $(STAMP)
	$(ULAP) run report variants --manifest ablations $(ARGS)

# Paper §4.5 / App. "LIBERO-Safety x pi0.5": VLA-only vs VLA-ULAP under a 3-step VLA delay, 10 generated /
# 5 executed, its own 5-from-5 predictor, 100 episodes per condition (manifests/latency.toml; reports/latency/).
latency: $(STAMP)
	$(ULAP) run --manifest latency $(ARGS)

# The ACT baseline beside VLA-ULAP, SP-VLA and RT-Cache on the robosuite chain (manifests/act.toml).
act: $(STAMP)
	$(ULAP) run --manifest act $(ARGS)

# VLA-ULAP on learned visuomotor base policies: default's robosuite and MetaWorld MT10 learned chains plus
# SO-101's, which is out of make all's hour (manifests/learned.toml; README "Learned base policies").
learned: $(STAMP)
	$(ULAP) run --manifest learned $(ARGS)

# MetaWorld MT50, four suites at 50 eval states per task (README: hours on 2 cores; made for Ray:
# `make mt50 ARGS="--executor ray --ray-address auto"`).
mt50: $(STAMP)
	$(ULAP) run --manifest metaworld_mt50 $(ARGS)

# One stage instance of a chain: `make run STAGE=evaluate:metaworld` (see `make status`).
run: $(STAMP)
	$(ULAP) run $(STAGE) --manifest $(MANIFEST) $(ARGS)

test: $(STAMP) chromium
	$(PY) -m pytest $(ARGS)

bench: $(STAMP)
	$(PY) bench/run_all.py

$(STAGES): $(STAMP)
	$(ULAP) run $@ --manifest $(MANIFEST) $(ARGS)

status: $(STAMP)
	$(ULAP) status --manifest $(MANIFEST)

verify: $(STAMP)
	$(ULAP) verify

clean:
	rm -rf artifacts reports/*/

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps openpi-client==0.1.2   # test-only; declares numpy<2 but works on numpy 2 (measured)
	$(PY) -m pip install -q --no-deps metaworld==3.1.1       # declares mujoco==3.3.0, runs on 3.9.0 (measured)
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

# Headless Chromium renders the report in one test; installed from Debian when possible, else that test skips.
chromium:
	@command -v chromium >/dev/null || { command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) || \
	  echo "note: chromium not installed; the report screenshot test will be skipped"; }
