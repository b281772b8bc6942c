# The two commands of the README: `make demo` and `make test`. Both bootstrap .venv (Python 3.12) themselves.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# First Python 3.12 found: on PATH, else a pyenv install.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12; do \
	command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null \
	&& { command -v $$p; break; }; done)
OUT ?= outputs/demo
DEMO_STEPS ?= 1000
PYTEST_ARGS ?=
# The suite runs on TEST_WORKERS processes (pytest-xdist), a test file to a worker so that each file's module
# fixtures are built once; most of its time is single-threaded lerobot-train / lerobot-eval subprocesses, so two
# workers use CI's two cores. TEST_WORKERS=0 runs it in one process. Every run lists its 25 slowest tests, so that
# a CI log says where the suite's time goes (it must stay well under CI's 20 minutes).
TEST_WORKERS ?= 2

.PHONY: venv ffmpeg-libs test lint format demo reliability demo-synthetic bench bench-segmentation bench-kitchen bench-kitchen-quick bench-ladder bench-train bench-pusht clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -n "$(PYTHON312)" || { echo "make: no Python 3.12 found (install it, or pass PYTHON312=/path/to/python3.12)" >&2; exit 1; }
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	@$(PY) -c "import torchcodec" >/dev/null 2>&1 || $(MAKE) --no-print-directory ffmpeg-libs
	@touch $@

# LeRobot's video decoder (torchcodec) loads FFmpeg's shared libraries (FFmpeg 4-8). Without them every
# LeRobot command prints ~80 lines of load errors before falling back to pyav. Where we may (root with
# apt-get, as on CI), install the distribution's FFmpeg libraries (not the ffmpeg program); else say how.
ffmpeg-libs:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "make: installing FFmpeg's shared libraries for torchcodec (apt-get)"; \
		apt-get update -qq >/dev/null && libs=$$(apt-cache depends ffmpeg | awk '/Depends: lib(av|sw|postproc)/ {print $$2}') \
		&& DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$libs >/dev/null \
		|| echo "make: could not install FFmpeg's libraries; LeRobot commands will print torchcodec load errors" >&2; \
	else \
		echo "make: torchcodec cannot load FFmpeg's shared libraries: install FFmpeg 4-8 (e.g. apt-get install ffmpeg)," \
			"or every LeRobot command prints ~80 lines of load errors (videos then decode with pyav)" >&2; \
	fi

test: $(STAMP)
	$(PY) -m pytest -q $(if $(filter-out 0,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile) --durations=25 $(PYTEST_ARGS)

# The code's line length and lint rules are in pyproject.toml ([tool.ruff]).
lint: $(STAMP)
	$(PY) -m ruff check lerobot_maseil tests benchmarks docs
	$(PY) -m ruff format --check lerobot_maseil tests benchmarks docs

format: $(STAMP)
	$(PY) -m ruff check --fix lerobot_maseil tests benchmarks docs
	$(PY) -m ruff format lerobot_maseil tests benchmarks docs

# Scripted kitchen data -> lerobot-train maseil -> lerobot-maseil-adapt -> lerobot-eval -> report (~25 min).
demo: $(STAMP)
	$(PY) -m lerobot_maseil.experiments.kitchen_protocol --source scripted --targets MBLS --out $(OUT) --train-steps $(DEMO_STEPS)

# MOCA alone on synthetic switching streams (a few minutes).
demo-synthetic: $(STAMP)
	$(PY) -m lerobot_maseil.demos.changepoint --out $(OUT)/synthetic

# Writes JSON + markdown tables to benchmarks/results/ (minutes; not part of `make test`).
bench: $(STAMP)
	$(PY) benchmarks/bench_moca.py --out benchmarks/results
	$(PY) benchmarks/bench_kitchen_replay.py
	$(PY) benchmarks/bench_kitchen_expert.py

# The E-step alone on the human demos, held out by order: why boundary F1 stays near 0.5 (~25 min on 2 cores);
# writes benchmarks/results/segmentation.{json,md}.
bench-segmentation: $(STAMP)
	$(PY) benchmarks/bench_segmentation.py --out benchmarks/results

# MASEIL vs goal-conditioned BC, ACT and diffusion: 2 sources x 3 orders x 3 seeds (<= 3 h on 2 cores);
# writes benchmarks/results/kitchen.{json,md} and plots. The quick mode (<= 15 min) writes under outputs/.
bench-kitchen: $(STAMP)
	$(PY) -m lerobot_maseil.experiments.kitchen_benchmark

bench-kitchen-quick: $(STAMP)
	$(PY) -m lerobot_maseil.experiments.kitchen_benchmark --quick

# lerobot-train's wall per step against the model's own step, LeRobot's reads vs the plugin's (fast_windows), per
# num_workers (~5 min on 2 cores; BENCH_TRAIN_ARGS=--full adds the config's 20,000 steps, ~17 min); writes
# benchmarks/results/train.{json,md}. Run it on a quiet machine: it times the whole CPU.
BENCH_TRAIN_ARGS ?=
bench-train: $(STAMP)
	$(PY) benchmarks/bench_train.py --out benchmarks/results $(BENCH_TRAIN_ARGS)

# Issue 14's ladder: the protocol with parts of MASEIL replaced by ground truth (DIAGNOSTIC rows), joint vs
# end-effector observations, both sources (~6 h on 2 cores for 3 seeds; LADDER_ARGS="--seeds 0" for one);
# writes benchmarks/results/ladder.{json,md}. Runs resume by stage under outputs/ladder.
LADDER_ARGS ?=
bench-ladder: $(STAMP)
	$(PY) -m lerobot_maseil.experiments.ladder $(LADDER_ARGS)

# The second environment: MASEIL vs LeRobot's ACT and diffusion on PushT (gym-pusht), scripted demos, equal
# steps and batch (PUSHT_ARGS="--seeds 0,1,2" for more seeds); writes benchmarks/results/pusht.{json,md}.
PUSHT_ARGS ?=
bench-pusht: $(STAMP)
	$(PY) -m lerobot_maseil.experiments.pusht $(PUSHT_ARGS)

# Every bad input of docs/reliability.md, run against the real tools; rewrites that table (~6 min, needs the demos).
reliability: $(STAMP)
	$(PY) docs/bad_inputs.py --out docs/reliability.md

clean:
	rm -rf $(VENV) outputs .pytest_cache
