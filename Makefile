# The two commands of the README: `make play` and `make test`. Everything else is here too.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
export SDL_AUDIODRIVER ?= dummy

.PHONY: setup play test test-slow lint bench models models-baselines models-seeds clean

# The shipped difflane model, rebuilt from scratch with the project's own commands (CPU; see README).
DATA_EPISODES ?= 300
EPOCHS ?= 10
PRETRAIN_EPOCHS ?= 3

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,distributed]'
	touch $@

# With a display: the interactive window. Without one: a headless video in videos/demo.mp4.
play: setup
	@if [ -n "$$DISPLAY$$WAYLAND_DISPLAY" ] && [ -z "$$CI" ]; then \
		$(PY) -m lanechange.play; \
	else \
		SDL_VIDEODRIVER=offscreen $(PY) -m lanechange.play --headless --video videos/demo.mp4; \
	fi

test: setup
	SDL_VIDEODRIVER=offscreen $(PY) -m pytest -q

test-slow: setup
	SDL_VIDEODRIVER=offscreen $(PY) -m pytest -q -m slow

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) -m lanechange.bench env --json
	$(PY) -m lanechange.bench planner --json
	$(PY) -m lanechange.bench agent --json

models: setup
	$(PY) -m lanechange.datagen --scenario mixed --episodes $(DATA_EPISODES) --seed 0 --out data/synth --workers 2
	$(PY) -m lanechange.train --config small --data data/synth --out runs/difflane-small --epochs $(EPOCHS) \
		--pretrain-epochs $(PRETRAIN_EPOCHS) --seed 0 --threads 1 --export models/difflane-small.pt
	$(PY) -m lanechange.datagen --scenario mixed --episodes $(DATA_EPISODES) --seed 0 --out data/teacher --workers 2 --teacher
	$(PY) -m lanechange.train --config small --data data/teacher --out runs/difflane-small-teacher --epochs $(EPOCHS) --lr 0.001 \
		--seed 0 --threads 1 --decision-label teacher --train-only decision-head --init-from models/difflane-small.pt \
		--export models/difflane-small-teacher.pt

# The baselines' models: Vanilla IL (il, il-opt) and DIPP (dipp) on the same data, and PPO.
models-baselines: setup
	$(PY) -m lanechange.train --config small --data data/synth --out runs/il-small --epochs 5 --imitation-only \
		--seed 0 --threads 1 --export models/il-small.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/dipp-small --epochs $(EPOCHS) --pretrain-epochs $(PRETRAIN_EPOCHS) \
		--seed 0 --threads 1 --planner dipp --export models/dipp-small.pt
	$(PY) -m lanechange.train_ppo --scenario mixed --timesteps 400000 --out runs/ppo --envs 2 --seed 0 --export models/ppo.zip

# The learned baselines' and difflane's models with three training seeds each, into models/seeds/
# (lanechange.compare --training-seeds aggregates its rows over them; docs/experiments.md). They read
# data/synth, which `make models` makes first.
models-seeds: setup
	$(PY) -m lanechange.train --config small --data data/synth --out runs/difflane-small-seed0 --epochs 10 --pretrain-epochs 3 --seed 0 --threads 1 --export models/seeds/difflane-small-seed0.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/difflane-small-seed1 --epochs 10 --pretrain-epochs 3 --seed 1 --threads 1 --export models/seeds/difflane-small-seed1.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/difflane-small-seed2 --epochs 10 --pretrain-epochs 3 --seed 2 --threads 1 --export models/seeds/difflane-small-seed2.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/il-small-seed0 --epochs 5 --imitation-only --seed 0 --threads 1 --export models/seeds/il-small-seed0.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/il-small-seed1 --epochs 5 --imitation-only --seed 1 --threads 1 --export models/seeds/il-small-seed1.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/il-small-seed2 --epochs 5 --imitation-only --seed 2 --threads 1 --export models/seeds/il-small-seed2.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/dipp-small-seed0 --epochs 10 --pretrain-epochs 3 --seed 0 --threads 1 --planner dipp --export models/seeds/dipp-small-seed0.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/dipp-small-seed1 --epochs 10 --pretrain-epochs 3 --seed 1 --threads 1 --planner dipp --export models/seeds/dipp-small-seed1.pt
	$(PY) -m lanechange.train --config small --data data/synth --out runs/dipp-small-seed2 --epochs 10 --pretrain-epochs 3 --seed 2 --threads 1 --planner dipp --export models/seeds/dipp-small-seed2.pt

clean:
	rm -rf $(VENV) .pytest_cache
