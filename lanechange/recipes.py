"""The commands that made the shipped models, in one place.

Each recipe is the exact command recorded in the provenance of what it made (``models/NAME.json``,
and for the data ``models/NAME.data-manifest.json``, a copy of the dataset's manifest). The missing-model messages of the
checkpoint loader and of the agents name these commands; tests/test_recipes.py checks that the
Makefile's ``models`` and ``models-baselines`` targets, the README and docs/method.md say the same.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

# the Makefile's variables, at their defaults: the values the shipped difflane model was made with
DATA_EPISODES = 300
EPOCHS = 10
PRETRAIN_EPOCHS = 3
MAKE_VARIABLES: dict[str, int] = {"DATA_EPISODES": DATA_EPISODES, "EPOCHS": EPOCHS, "PRETRAIN_EPOCHS": PRETRAIN_EPOCHS}


@dataclass(frozen=True)
class Recipe:
    """One shipped artefact and the command that makes it."""

    name: str
    module: str  # run as ``python -m MODULE``
    args: tuple[str, ...]
    makes: str  # the path it writes, relative to the repository root
    target: str  # the Makefile target that runs it
    needs: tuple[str, ...] = ()  # recipes to run first

    @property
    def argv(self) -> list[str]:
        return ["python", "-m", self.module, *self.args]

    @property
    def command(self) -> str:
        return shlex.join(self.argv)


def _args(line: str) -> tuple[str, ...]:
    return tuple(shlex.split(line))


RECIPES: dict[str, Recipe] = {
    r.name: r
    for r in (
        Recipe(
            "data",
            "lanechange.datagen",
            _args(f"--scenario mixed --episodes {DATA_EPISODES} --seed 0 --out data/synth --workers 2"),
            makes="data/synth",
            target="models",
        ),
        Recipe(
            "difflane-small",
            "lanechange.train",
            _args(
                f"--config small --data data/synth --out runs/difflane-small --epochs {EPOCHS} --pretrain-epochs {PRETRAIN_EPOCHS} "
                "--seed 0 --threads 1 --export models/difflane-small.pt"
            ),
            makes="models/difflane-small.pt",
            target="models",
            needs=("data",),
        ),
        Recipe(
            "teacher-data",
            "lanechange.datagen",
            _args(f"--scenario mixed --episodes {DATA_EPISODES} --seed 0 --out data/teacher --workers 2 --teacher"),
            makes="data/teacher",
            target="models",
        ),
        Recipe(
            "difflane-small-teacher",
            "lanechange.train",
            _args(
                f"--config small --data data/teacher --out runs/difflane-small-teacher --epochs {EPOCHS} --lr 0.001 --seed 0 "
                "--threads 1 --decision-label teacher --train-only decision-head --init-from models/difflane-small.pt "
                "--export models/difflane-small-teacher.pt"
            ),
            makes="models/difflane-small-teacher.pt",
            target="models",
            needs=("difflane-small", "teacher-data"),
        ),
        Recipe(
            "il-small",
            "lanechange.train",
            _args(
                "--config small --data data/synth --out runs/il-small --epochs 5 --imitation-only "
                "--seed 0 --threads 1 --export models/il-small.pt"
            ),
            makes="models/il-small.pt",
            target="models-baselines",
            needs=("data",),
        ),
        Recipe(
            "dipp-small",
            "lanechange.train",
            _args(
                f"--config small --data data/synth --out runs/dipp-small --epochs {EPOCHS} --pretrain-epochs {PRETRAIN_EPOCHS} "
                "--seed 0 --threads 1 --planner dipp --export models/dipp-small.pt"
            ),
            makes="models/dipp-small.pt",
            target="models-baselines",
            needs=("data",),
        ),
        Recipe(
            "ppo",
            "lanechange.train_ppo",
            _args("--scenario mixed --timesteps 400000 --out runs/ppo --envs 2 --seed 0 --export models/ppo.zip"),
            makes="models/ppo.zip",
            target="models-baselines",
        ),
    )
}


# the models trained with several seeds (``make models-seeds``), each seed's into SEEDS_FOLDER
TRAINING_SEEDS = (0, 1, 2)
SEEDED_MODELS = ("difflane-small", "il-small", "dipp-small")
SEEDS_FOLDER = "seeds"


def seeded_model_path(path: str | Path, seed: int) -> Path:
    """Where training seed ``seed`` of the model at ``path`` lives: ``DIR/seeds/STEM-seedS.SUFFIX``
    (``models/difflane-small.pt`` -> ``models/seeds/difflane-small-seed1.pt``)."""
    path = Path(path)
    return path.parent / SEEDS_FOLDER / f"{path.stem}-seed{seed}{path.suffix}"


def seeded_recipe(name: str, seed: int) -> Recipe:
    """The recipe ``name`` with ``--seed seed``, its run folder ``runs/NAME-seedS`` and its model in
    :func:`seeded_model_path`; its target is ``models-seeds``."""
    base = RECIPES[name]
    makes = seeded_model_path(base.makes, seed).as_posix()
    given = {"--seed": str(seed), "--out": f"runs/{name}-seed{seed}", "--export": makes}
    args = list(base.args)
    for flag, value in given.items():
        args[args.index(flag) + 1] = value
    return Recipe(f"{name}-seed{seed}", base.module, tuple(args), makes=makes, target="models-seeds", needs=base.needs)


SEED_RECIPES: dict[str, Recipe] = {r.name: r for r in (seeded_recipe(n, s) for n in SEEDED_MODELS for s in TRAINING_SEEDS)}


def model_recipe(path: str | Path, default: str = "difflane-small") -> str:
    """The recipe whose artefact has this file name (``models/difflane-small-teacher.pt`` ->
    ``difflane-small-teacher``); ``default`` for any other name."""
    name = Path(path).name
    return next((r.name for r in RECIPES.values() if r.module == "lanechange.train" and Path(r.makes).name == name), default)


def how_to_make(name: str) -> str:
    """``train and export one with `COMMAND` (after `COMMAND`)``: the phrase a missing-model message ends with."""
    recipe = RECIPES[name]
    verb = "make one with" if recipe.module == "lanechange.datagen" else "train and export one with"
    first = "".join(f" (after `{RECIPES[need].command}`)" for need in recipe.needs)
    return f"{verb} `{recipe.command}`{first}"
