"""lanechange.recipes: each recipe is the command that made its shipped artefact, and every place that
tells a user how to make one (the Makefile, the README, docs/method.md, the missing-model messages)
says exactly that command."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
from model_checks import assert_only_the_decision_head_differs
from repo import ROOT

from agents import make_agent
from lanechange.model.checkpoint import load_checkpoint
from lanechange.recipes import MAKE_VARIABLES, RECIPES, SEED_RECIPES, how_to_make

# where the provenance of what each recipe made is recorded
PROVENANCE = {
    "data": "models/difflane-small.data-manifest.json",
    "difflane-small": "models/difflane-small.json",
    "teacher-data": "models/difflane-small-teacher.data-manifest.json",
    "difflane-small-teacher": "models/difflane-small-teacher.json",
    "il-small": "models/il-small.json",
    "dipp-small": "models/dipp-small.json",
    "ppo": "models/ppo.json",
}


# ---------------------------------------------------------------------- the truth: what made the shipped models
@pytest.mark.parametrize("name", list(RECIPES))
def test_each_recipe_is_the_command_recorded_with_what_it_made(name):
    recipe = RECIPES[name]
    assert json.loads((ROOT / PROVENANCE[name]).read_text())["command"] == recipe.command
    flag = "--out" if recipe.module == "lanechange.datagen" else "--export"
    assert recipe.args[recipe.args.index(flag) + 1] == recipe.makes
    if recipe.module != "lanechange.datagen":
        assert (ROOT / recipe.makes).is_file()


def test_the_shipped_models_were_trained_on_what_the_data_recipe_makes():
    manifest = json.loads((ROOT / PROVENANCE["data"]).read_text())
    for name in ("difflane-small", "il-small", "dipp-small"):
        made = json.loads((ROOT / PROVENANCE[name]).read_text())
        recipe = RECIPES[name]
        assert made["data_hash"] == manifest["content_hash"] and made["data"] == RECIPES["data"].makes, name
        assert recipe.needs == ("data",) and recipe.args[recipe.args.index("--data") + 1] == RECIPES["data"].makes
        assert made["epochs"] == int(recipe.args[recipe.args.index("--epochs") + 1]), name


def test_the_teacher_model_is_the_shipped_model_with_a_head_trained_on_the_teacher_data():
    manifest = json.loads((ROOT / PROVENANCE["teacher-data"]).read_text())
    made = json.loads((ROOT / PROVENANCE["difflane-small-teacher"]).read_text())
    assert made["data_hash"] == manifest["content_hash"] and made["data"] == RECIPES["teacher-data"].makes
    assert "teacher" in manifest["labels"] and made["train_settings"]["train_only"] == "decision-head"
    parent = json.loads((ROOT / PROVENANCE["difflane-small"]).read_text())
    assert made["init_from"] == {"checkpoint": RECIPES["difflane-small"].makes, "data_hash": parent["data_hash"]}
    base, child = load_checkpoint(ROOT / RECIPES["difflane-small"].makes), load_checkpoint(ROOT / RECIPES["difflane-small-teacher"].makes)
    assert_only_the_decision_head_differs(base, child)


# ---------------------------------------------------------------------- the Makefile
def makefile() -> tuple[dict[str, str], dict[str, list[list[str]]]]:
    """The Makefile's variables (as written) and each target's recipe lines, continuation lines joined,
    every ``$(NAME)`` replaced by its value, split as the shell would."""
    text = (ROOT / "Makefile").read_text().replace("\\\n", " ")
    variables: dict[str, str] = {}
    targets: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("\t") and current is not None:
            targets[current].append(line.strip())
            continue
        current = None
        if m := re.fullmatch(r"(?:export )?([A-Za-z_]+) *(?:\?=|:=|=) *(.*)", line):
            variables[m[1]] = m[2].strip()
        elif m := re.fullmatch(r"([a-z][\w-]*):.*", line):
            current = m[1]
            targets[current] = []

    def expand(value: str) -> str:
        while m := re.search(r"\$\(([A-Za-z_]+)\)", value):
            value = value[: m.start()] + variables[m[1]] + value[m.end() :]
        return value

    return variables, {t: [shlex.split(expand(line)) for line in lines] for t, lines in targets.items()}


def test_the_makefiles_variables_default_to_the_recipes_values():
    variables, _ = makefile()
    assert {k: variables[k] for k in MAKE_VARIABLES} == {k: str(v) for k, v in MAKE_VARIABLES.items()}


def test_the_model_targets_run_one_command_per_recipe_in_order():
    variables, targets = makefile()
    python = f"{variables['VENV']}/bin/python"
    for target in ("models", "models-baselines"):
        ran = [argv[2] for argv in targets[target] if argv[:2] == [python, "-m"]]
        assert len(ran) == len(targets[target]), (target, targets[target])  # nothing else runs there
        assert ran == [r.module for r in RECIPES.values() if r.target == target]


@pytest.mark.parametrize("name", list(RECIPES))
def test_the_makefile_target_runs_the_recipe(name):
    recipe = RECIPES[name]
    variables, targets = makefile()
    python = f"{variables['VENV']}/bin/python"  # $(PY): the project's venv, where the recipe says python
    position = [r.name for r in RECIPES.values() if r.target == recipe.target].index(name)
    argv = targets[recipe.target][position]
    assert argv[0] == python and argv[1:] == recipe.argv[1:]


# ---------------------------------------------------------------------- the README and docs/method.md
def doc_commands(path: Path) -> list[list[str]]:
    """Every ``python -m lanechange.*`` command in the markdown file: the lines of its code blocks
    (continuation lines joined, comments dropped) and its inline code spans."""
    text = path.read_text()
    found = []
    for block in re.findall(r"^```[a-z]*\n(.*?)^```", text, re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            argv = shlex.split(line, comments=True)
            if argv[:2] == ["python", "-m"]:
                found.append(argv)
    found += [shlex.split(span) for span in re.findall(r"`(python -m lanechange\.[^`\n]+)`", text)]
    return found


def recipe_mentions(path: Path, name: str) -> list[list[str]]:
    """The doc's commands that run the recipe's module to make the recipe's artefact."""
    recipe = RECIPES[name]

    def writes(argv: list[str]) -> bool:
        return any(flag in ("--export", "--out") and value == recipe.makes for flag, value in zip(argv, argv[1:], strict=False))

    return [argv for argv in doc_commands(path) if argv[2] == recipe.module and writes(argv)]


@pytest.mark.parametrize("name", list(RECIPES))
def test_the_readme_gives_each_recipe_exactly(name):
    mentions = recipe_mentions(ROOT / "README.md", name)
    assert mentions and all(argv == RECIPES[name].argv for argv in mentions), mentions


@pytest.mark.parametrize("name", list(RECIPES))
def test_the_method_doc_gives_each_recipe_exactly(name):
    mentions = recipe_mentions(ROOT / "docs" / "method.md", name)
    assert mentions and all(argv == RECIPES[name].argv for argv in mentions), mentions


def test_the_doc_reader_finds_a_continued_line_and_an_inline_command(tmp_path):
    doc = tmp_path / "d.md"
    doc.write_text("```bash\npython -m lanechange.train --a 1 \\\n    --b 2  # note\n```\nsee (`python -m lanechange.datagen --out x`).\n")
    assert doc_commands(doc) == [
        ["python", "-m", "lanechange.train", "--a", "1", "--b", "2"],
        ["python", "-m", "lanechange.datagen", "--out", "x"],
    ]


# ---------------------------------------------------------------------- the messages
def _missing(build) -> str:
    with pytest.raises(FileNotFoundError) as exc:
        build()
    return str(exc.value)


@pytest.mark.parametrize(
    "what, recipe",
    [
        ("loader", "difflane-small"),
        ("difflane", "difflane-small"),
        ("dipp", "dipp-small"),
        ("difflane-reference-lane", "difflane-small"),
        ("il", "il-small"),
        ("il-opt", "il-small"),
    ]
    + [("ppo", "ppo"), ("difflane-teacher-single-start", "difflane-small-teacher"), ("loader", "difflane-small-teacher")],
)
def test_a_missing_model_names_the_recipe_that_makes_it(tmp_path, what, recipe):
    path = tmp_path / ("difflane-small-teacher.pt" if recipe == "difflane-small-teacher" else "none.pt")
    msg = _missing(lambda: load_checkpoint(path) if what == "loader" else make_agent(what, checkpoint=path))
    assert str(path) in msg and msg.endswith(how_to_make(recipe))
    assert f"`{RECIPES[recipe].command}`" in msg
    for need in RECIPES[recipe].needs:
        assert f"(after `{RECIPES[need].command}`)" in msg


def test_other_copies_of_the_commands_agree():
    """Modules owned elsewhere that still hold a copy of a recipe's command."""
    from agents.ppo import TRAIN_COMMAND

    assert TRAIN_COMMAND == RECIPES["ppo"].command


# ---------------------------------------------------------------------- the training seeds (make models-seeds)
def test_the_seeds_target_runs_each_seed_recipe_in_order():
    variables, targets = makefile()
    python = f"{variables['VENV']}/bin/python"
    assert targets["models-seeds"] == [[python, *r.argv[1:]] for r in SEED_RECIPES.values()]


@pytest.mark.parametrize("name", list(SEED_RECIPES))
def test_each_seed_model_was_made_by_its_recipe(name):
    recipe = SEED_RECIPES[name]
    made = json.loads((ROOT / recipe.makes).with_suffix(".json").read_text())
    assert made["command"] == recipe.command and made["seed"] == int(recipe.args[recipe.args.index("--seed") + 1])
    base = json.loads((ROOT / PROVENANCE[name.rsplit("-seed", 1)[0]]).read_text())
    assert made["data_hash"] == base["data_hash"]  # the shipped model's data


@pytest.mark.parametrize("name", ["il-small", "dipp-small"])
def test_seed_zero_of_il_and_dipp_is_the_shipped_model_tensor_for_tensor(name):
    """Their recipes at today's code make the shipped models again (difflane's shipped model is older: its .json)."""
    import torch

    shipped = torch.load(ROOT / RECIPES[name].makes, weights_only=True)
    again = torch.load(ROOT / SEED_RECIPES[f"{name}-seed0"].makes, weights_only=True)
    for part in ("model", "weights"):
        assert shipped[part].keys() == again[part].keys()
        assert all(torch.equal(shipped[part][k], again[part][k]) for k in shipped[part]), part
