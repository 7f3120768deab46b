# Two entry points for a fresh clone:
#   make demo   set up .venv if needed and run the main job on its default
#   make test   set up .venv if needed and run the whole test suite
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo

.PHONY: setup demo test lint bench figures clean

setup: $(STAMP)

# The one place that knows how to install everything (lerobot recipe included).
$(STAMP): pyproject.toml Makefile
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --quiet torch==2.14.1 torchvision==0.29.1
	$(PIP) install --quiet -e '.[lerobot,dev,bench,ray]'
	# lerobot 0.4.x pins torch<2.11; its dataset side works with torch 2.14, so
	# install it without its dependency pins (the dataset requirements come from
	# the [lerobot] extra above).
	$(PIP) install --quiet --no-deps lerobot==0.4.4
	# numba compiles the avoidance engine's loops once per machine (about 25 s)
	$(PY) -c "from torchpromp.avoid.precompile import warm_up; warm_up()"
	touch $(STAMP)

# The main job on its built-in default: the WAM reach recipe (datasets/wam_reach.toml).
demo: $(STAMP)
	HF_HUB_OFFLINE=1 $(VENV)/bin/torchpromp generate --out $(OUT) --overwrite

test: $(STAMP)
	HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 MPLBACKEND=Agg $(PY) -m pytest

bench: $(STAMP)
	THP_MEM_ALLOC_ENABLE=1 $(PY) scripts/bench_conditioning.py --json runs/bench_conditioning.json

figures: $(STAMP)
	$(PY) scripts/plot_promp_figures.py --out runs/figures

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
