# The two commands of the README: `make play` and `make test`. Everything else is here too.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3
export SDL_AUDIODRIVER ?= dummy

.PHONY: setup play test test-slow lint bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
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

clean:
	rm -rf $(VENV) .pytest_cache
