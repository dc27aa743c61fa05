"""Rows over training seeds (lanechange.training_seeds, lanechange.compare --training-seeds): each seed's
model drives the same episodes, the row holds the per-episode mean over the seeds, and a missing seed
model is refused before anything runs."""

import json
import math
import shutil

import pytest
from tiny_runs import QUICK_TRAIN_ARGS as QUICK

from lanechange import compare, train
from lanechange.cli import UsageError
from lanechange.metrics import aggregate
from lanechange.paired import paired_differences
from lanechange.recipes import RECIPES, SEED_RECIPES, seeded_model_path, seeded_recipe
from lanechange.training_seeds import seed_averaged_episodes, seed_models, training_seed_list

SHORT = '{"duration": 1.5}'


def _ep(seed, **values):
    return {"seed": seed, "family": "slow_leader", "collision": 0.0, "progress_m": 100.0, **values}


def test_a_seed_averaged_episode_is_the_mean_over_the_seeds():
    per_seed = {
        0: [_ep(1, collision=1.0, progress_m=90.0), _ep(2, olc_rate=None)],
        1: [_ep(1, progress_m=120.0), _ep(2, olc_rate=0.5)],
        2: [_ep(1, progress_m=150.0), _ep(2, olc_rate=math.nan), _ep(3)],  # episode 3: only this seed finished it
    }
    eps = seed_averaged_episodes(per_seed)
    assert [e["seed"] for e in eps] == [1, 2]  # an episode a seed lost leaves the average
    first, second = eps
    assert first["collision"] == pytest.approx(1 / 3)  # the share of seeds that collided
    assert first["progress_m"] == pytest.approx(120.0)
    assert second["olc_rate"] == 0.5  # the mean of the seeds where it is defined
    assert first["family"] == "slow_leader" and first["training_seeds"] == 3
    assert aggregate(eps)["collision_rate"]["mean"] == pytest.approx(1 / 6)


def test_seed_differing_labels_are_not_invented():
    eps = seed_averaged_episodes({0: [_ep(1, family="a")], 1: [_ep(1, family="b")]})
    assert eps[0]["family"] is None


@pytest.mark.parametrize("text", ["0", "0,0", "a,b", "-1,2", ""])
def test_bad_training_seeds_are_one_line_errors(text):
    with pytest.raises(UsageError, match="--training-seeds"):
        training_seed_list(text)


def test_a_seed_recipe_is_its_models_recipe_with_the_seed():
    assert seeded_model_path("models/difflane-small.pt", 2).as_posix() == "models/seeds/difflane-small-seed2.pt"
    recipe = seeded_recipe("dipp-small", 1)
    base = RECIPES["dipp-small"].args
    changed = {flag: (a, b) for flag, a, b in zip(base, base[1:], recipe.args[1:], strict=False) if a != b}
    assert changed == {
        "--out": ("runs/dipp-small", "runs/dipp-small-seed1"),
        "--seed": ("0", "1"),
        "--export": ("models/dipp-small.pt", recipe.makes),
    }
    assert recipe.makes == "models/seeds/dipp-small-seed1.pt" and recipe.target == "models-seeds"
    assert set(SEED_RECIPES) == {f"{m}-seed{s}" for m in ("difflane-small", "il-small", "dipp-small") for s in (0, 1, 2)}


@pytest.fixture(scope="module")
def seeded_models(tmp_path_factory, tiny_dataset):
    """A tiny difflane model (the rows' default) and its training seeds 0 and 1 beside it, in seeds/."""
    root = tmp_path_factory.mktemp("seeded")
    base = [*QUICK, "--data", str(tiny_dataset), "--epochs", "1", "--pretrain-epochs", "0"]
    for seed in (0, 1):
        path = seeded_model_path(root / "difflane.pt", seed)
        assert train.main([*base, "--seed", str(seed), "--out", str(root / f"run{seed}"), "--export", str(path)]) == 0
    shutil.copy(seeded_model_path(root / "difflane.pt", 0), root / "difflane.pt")
    return root


def _compare(out, models, *extra):
    model = models / "difflane.pt"
    rows = "--agents idm,difflane,difflane-cv-prediction --episodes 2 --seed 100 --scenario slow-leader --fig3-step 2".split()
    paths = ["--out", str(out), "--data", str(out / "nowhere"), "--checkpoint", f"difflane={model},difflane-cv-prediction={model}"]
    return compare.main([*rows, "--scenario-config", SHORT, *paths, *extra])


def test_compare_runs_each_seed_and_shows_the_mean_over_them(tmp_path, seeded_models):
    out = tmp_path / "cmp"
    assert _compare(out, seeded_models, "--training-seeds", "0,1") == 0
    doc = json.loads((out / "results.json").read_text())
    assert list(doc["results"]) == ["idm", "difflane", "difflane-cv-prediction"]
    assert list(doc["agent_sources"]) == list(doc["results"]) and doc["agent_sources"]["difflane"]["settings"]["starts"] == "lanes"
    assert doc["training_seeds"]["seeds"] == [0, 1] and set(doc["training_seeds"]["models"]) == {"difflane", "difflane-cv-prediction"}
    for row in ("difflane", "difflane-cv-prediction"):
        per_seed = [json.loads((out / f"training-seed-{s}" / "results.json").read_text())["results"][row]["episodes"] for s in (0, 1)]
        merged = doc["results"][row]["episodes"]
        for i, ep in enumerate(merged):
            assert ep["progress_m"] == pytest.approx((per_seed[0][i]["progress_m"] + per_seed[1][i]["progress_m"]) / 2)
        assert doc["results"][row]["per_training_seed"]["1"]["aggregate"] == aggregate(per_seed[1])
    assert "training_seeds" not in doc["results"]["idm"]["episodes"][0]  # idm loads no model: one run
    assert {row: w["episodes"] for row, w in doc["episode_wall"].items()} == {"idm": 2, "difflane": 4, "difflane-cv-prediction": 4}
    # the paired section pairs the seed-averaged rows on the episode seeds
    diff = paired_differences(doc["results"]["difflane"]["episodes"], doc["results"]["difflane-cv-prediction"]["episodes"], ("progress_m",))
    report = (out / "report.md").read_text()
    assert "## Training seeds 0, 1" in report and "| difflane seed 1 |" in report
    assert f"{diff['progress_m']['diff']:+.2f}" in report.split("## Paired differences from difflane")[1]


def test_a_missing_seed_model_is_refused_before_anything_runs(tmp_path, seeded_models):
    out = tmp_path / "cmp"
    with pytest.raises(UsageError) as exc:
        _compare(out, seeded_models, "--training-seeds", "0,1,2")
    msg = str(exc.value)
    assert "nothing was run" in msg and str(seeded_model_path(seeded_models / "difflane.pt", 2)) in msg
    assert "difflane, training seed 2" in msg and "difflane-cv-prediction, training seed 2" in msg
    assert not (out / "results.json").exists()


def test_a_missing_seed_of_a_shipped_model_names_its_recipe(tmp_path):
    class Loaded:
        model_path = tmp_path / "il-small.pt"

    with pytest.raises(UsageError) as exc:
        seed_models(["il", "idm"], {"il": Loaded(), "idm": object()}, (0, 7), single=set())
    msg = str(exc.value)
    assert f"`make models-seeds` makes them, this one with `{SEED_RECIPES['il-small-seed0'].command}`" in msg
    assert f"{tmp_path / 'seeds' / 'il-small-seed7.pt'}; train it as {tmp_path / 'il-small.pt'} was, with --seed 7" in msg
    assert "idm" not in msg  # it loads no model
    assert seed_models(["il"], {"il": Loaded()}, (0, 7), single={"il"}) == {}


def test_an_unknown_single_model_agent_is_refused(tmp_path):
    with pytest.raises(UsageError, match="nosuch"):
        compare.main(["--agents", "idm,il", "--training-seeds", "0,1", "--single-model", "nosuch", "--out", str(tmp_path / "o")])
