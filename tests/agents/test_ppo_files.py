"""PPO model files are read without unpickling: a crafted zip runs no code, a broken one is one line
naming it, and the shipped model acts exactly as SB3's own loader makes it act."""

import base64
import io
import json
import pickle
import shutil
import zipfile
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_checks import bad_positive_floats, ints_below, not_a_number, refusal
from hypothesis import given, settings
from hypothesis import strategies as st
from repo import ROOT

from agents.ppo import DEFAULT_CHECKPOINT, TRAIN_COMMAND, PPOAgent, read_ppo_zip
from envs import make_env
from lanechange import compare, evaluate, train_ppo
from lanechange.errors import ModelFileError
from lanechange.ppo_settings import SHIPPED, PPOSettings

SHORT = '{"duration": 2.0}'
TINY = ["--n-steps", "64", "--batch-size", "32", "--n-epochs", "2", "--net-arch", "32,32", "--scenario-config", SHORT, "--envs", "1"]


class Touch:
    """Unpickling this object creates the file at ``path`` (what a crafted model file would do)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))  # creates the file, leaves no handle open


def entries(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {name: z.read(name) for name in z.namelist()}


def write_zip(path: Path, content: dict[str, bytes]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as z:
        for name, data in content.items():
            z.writestr(name, data)
    return path


def hostile_data(data: bytes, marker: Path) -> bytes:
    """SB3's ``data`` entry with every ``:serialized:`` field replaced by a payload creating ``marker``."""
    doc = json.loads(data)
    payload = base64.b64encode(pickle.dumps(Touch(marker))).decode()
    for value in doc.values():
        if isinstance(value, dict) and ":serialized:" in value:
            value[":serialized:"] = payload
    return json.dumps(doc).encode()


def tensor_file(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@pytest.fixture(scope="module")
def shipped() -> dict[str, bytes]:
    return entries(DEFAULT_CHECKPOINT)


def test_the_payload_would_run_under_sb3s_loader(shipped, tmp_path):
    """The crafted data is live: SB3's json_to_data (what PPO.load runs) creates the marker."""
    from stable_baselines3.common.save_util import json_to_data

    marker = tmp_path / "ran"
    json_to_data(hostile_data(shipped["data"], marker).decode())
    assert marker.exists()


def test_crafted_data_is_never_decoded_by_the_agent(shipped, tmp_path):
    marker = tmp_path / "ran"
    path = write_zip(tmp_path / "crafted.zip", {**shipped, "data": hostile_data(shipped["data"], marker)})
    agent, clean = PPOAgent(path), PPOAgent()
    obs = np.random.default_rng(1).uniform(-5, 5, size=(20, 10, 6)).astype(np.float32)
    assert [int(agent.policy.predict(o, deterministic=True)[0]) for o in obs] == [
        int(clean.policy.predict(o, deterministic=True)[0]) for o in obs
    ]
    assert not marker.exists()


def test_crafted_zip_through_evaluate_and_compare_is_one_line_and_runs_nothing(shipped, tmp_path):
    marker = tmp_path / "ran"
    bad = write_zip(tmp_path / "crafted.zip", {"data": hostile_data(shipped["data"], marker)})  # no tensors
    with pytest.raises(ModelFileError, match="policy.pth"):
        PPOAgent(bad)
    args = ["--agents", "ppo", "--checkpoint", f"ppo={bad}", "--episodes", "1", "--out", str(tmp_path / "ev")]
    line = refusal(evaluate.main, args)
    assert line.startswith("error: ") and str(bad) in line and "policy.pth" in line
    line = refusal(compare.main, ["--preset", "", "--agents", "ppo", "--checkpoint", f"ppo={bad}", "--out", str(tmp_path / "cmp")])
    assert str(bad) in line
    assert not marker.exists() and not (tmp_path / "ev").exists() and not (tmp_path / "cmp").exists()


def test_crafted_but_complete_zip_evaluates_without_running_its_payload(shipped, tmp_path):
    marker = tmp_path / "ran"
    path = write_zip(tmp_path / "crafted.zip", {**shipped, "data": hostile_data(shipped["data"], marker)})
    out = tmp_path / "ev"
    args = ["--agents", "ppo", "--checkpoint", f"ppo={path}", "--episodes", "1", "--seed", "100000", "--out", str(out)]
    with pytest.raises(SystemExit) as exc:
        from lanechange.cli import run_cli

        run_cli(evaluate.main, [*args, "--scenario-config", '{"duration": 1.0}'])
    assert exc.value.code == 0
    doc = json.loads((out / "results.json").read_text())
    assert not doc["errors"] and len(doc["results"]["ppo"]["episodes"]) == 1
    assert not marker.exists()


# ---------------------------------------------------------------------- broken files
def _state(shipped) -> dict:
    return torch.load(io.BytesIO(shipped["policy.pth"]), weights_only=True)


def _with_policy(shipped, change) -> dict[str, bytes]:
    state = _state(shipped)
    change(state)
    return {**shipped, "policy.pth": tensor_file(state)}


def _nan(state) -> None:
    state["mlp_extractor.value_net.2.weight"][3, 4] = float("nan")


def _narrow_action_net(state) -> None:
    state["action_net.weight"] = torch.zeros(5, 128)


def _four_actions(state) -> None:
    state["action_net.weight"], state["action_net.bias"] = torch.zeros(4, 256), torch.zeros(4)


def _odd_inputs(state) -> None:
    state["mlp_extractor.policy_net.0.weight"] = torch.zeros(256, 61)


def _int_weights(state) -> None:
    state["value_net.bias"] = torch.zeros(1, dtype=torch.int64)


BROKEN = {
    "truncated": lambda s, d: DEFAULT_CHECKPOINT.read_bytes()[:5000],
    "random bytes": lambda s, d: np.random.default_rng(0).bytes(4096),
    "empty": lambda s, d: b"",
    "no policy.pth": lambda s, d: {k: v for k, v in s.items() if k != "policy.pth"},
    "no data": lambda s, d: {k: v for k, v in s.items() if k != "data"},
    "data not json": lambda s, d: {**s, "data": b"\x80not json"},
    "policy.pth garbage": lambda s, d: {**s, "policy.pth": b"PK\x03\x04 not a torch file"},
    "nan weights": lambda s, d: _with_policy(s, _nan),
    "wrong action_net shape": lambda s, d: _with_policy(s, _narrow_action_net),
    "four actions": lambda s, d: _with_policy(s, _four_actions),
    "inputs not LaneObservation rows": lambda s, d: _with_policy(s, _odd_inputs),
    "integer weights": lambda s, d: _with_policy(s, _int_weights),
    "a list, not a state dict": lambda s, d: {**s, "policy.pth": tensor_file([torch.zeros(3)])},
    "pickled policy.pth": lambda s, d: {**s, "policy.pth": tensor_file({"action_net.weight": Touch(d / "ran")})},
    "pickled policy_kwargs": lambda s, d: {**s, "data": _pickled_policy_kwargs(s["data"])},
}


def _pickled_policy_kwargs(data: bytes) -> bytes:
    doc = json.loads(data)
    doc["policy_kwargs"] = {":type:": "<class 'dict'>", ":serialized:": base64.b64encode(pickle.dumps({"net_arch": [256, 256]})).decode()}
    return json.dumps(doc).encode()


@pytest.mark.parametrize("case", list(BROKEN))
def test_broken_model_file_is_one_line_naming_it(shipped, tmp_path, case):
    made = BROKEN[case](shipped, tmp_path)
    path = tmp_path / "model.zip"
    if isinstance(made, dict):
        write_zip(path, made)
    else:
        path.write_bytes(made)
    with pytest.raises(ModelFileError):
        PPOAgent(path)
    line = refusal(evaluate.main, ["--agents", "ppo", "--checkpoint", f"ppo={path}", "--episodes", "1", "--out", str(tmp_path / "ev")])
    assert line.startswith("error: ") and str(path) in line
    assert "weights_only" not in line and "Traceback" not in line
    assert not (tmp_path / "ran").exists() and not (tmp_path / "ev").exists()


def test_a_directory_is_refused(tmp_path):
    folder = tmp_path / "model.zip"
    folder.mkdir()
    line = refusal(evaluate.main, ["--agents", "ppo", "--checkpoint", f"ppo={folder}", "--episodes", "1", "--out", str(tmp_path / "ev")])
    assert str(folder) in line and "directory" in line


def test_pickled_tensor_file_is_refused_without_advice_to_unpickle(shipped, tmp_path):
    path = write_zip(tmp_path / "model.zip", BROKEN["pickled policy.pth"](shipped, tmp_path))
    with pytest.raises(ModelFileError) as exc:
        read_ppo_zip(path)
    msg = str(exc.value)
    assert "policy.pth" in msg and "pickled" in msg and "weights_only" not in msg and "False" not in msg
    assert exc.value.__cause__ is None and exc.value.__suppress_context__
    assert not (tmp_path / "ran").exists()


# ---------------------------------------------------------------------- the shipped model
def test_shipped_model_acts_exactly_as_sb3_loads_it():
    from stable_baselines3 import PPO

    agent = PPOAgent()
    ref = PPO.load(DEFAULT_CHECKPOINT, device="cpu")  # trusted file, in the test only
    assert agent.observation_space == ref.observation_space and agent.policy.action_space == ref.action_space
    rng = np.random.default_rng(0)
    obs = np.concatenate([rng.uniform(-5, 5, (200, 10, 6)), rng.normal(0, 0.5, (200, 10, 6))]).astype(np.float32)
    ours = [int(agent.policy.predict(o, deterministic=True)[0]) for o in obs]
    theirs = [int(ref.predict(o, deterministic=True)[0]) for o in obs]
    assert ours == theirs and len(set(ours)) >= 3
    with torch.no_grad():
        batch = torch.as_tensor(obs)
        assert torch.equal(agent.policy.get_distribution(batch).distribution.logits, ref.policy.get_distribution(batch).distribution.logits)

    env = make_env("mixed", {"action_type": "discrete", "duration": 4.0})
    o, _ = env.reset(seed=100000)
    agent.reset(env)
    actions = []
    for _ in range(40):
        a = agent.act(env, o)
        assert a == int(ref.predict(o, deterministic=True)[0])
        actions.append(a)
        o, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    assert len(actions) >= 10


def test_building_the_policy_leaves_the_torch_generator_alone():
    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    PPOAgent()
    assert torch.equal(torch.rand(3), expected)


# ---------------------------------------------------------------------- train_ppo --resume
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ppo_files") / "run"
    assert train_ppo.main(["--timesteps", "64", "--out", str(out), "--seed", "0", *TINY]) == 0
    assert (out / "checkpoints" / "ppo_64_steps.zip").exists()
    return out


def _resume(out: Path, timesteps: int) -> list[str]:
    return ["--timesteps", str(timesteps), "--out", str(out), "--seed", "0", "--resume", *TINY]


def test_resume_restores_what_sb3s_loader_restores(tiny_run, tmp_path):
    from stable_baselines3 import PPO

    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    ckpt_path = out / "checkpoints" / "ppo_64_steps.zip"
    args = train_ppo.build_parser().parse_args(_resume(out, 128))
    settings = PPOSettings(**{f.name: getattr(args, f.name) for f in fields(PPOSettings)})
    ckpt = train_ppo.read_checkpoint(ckpt_path, 64, settings, (10, 6))
    venv = train_ppo.training_env(settings, json.loads(SHORT), out, start=64)
    try:
        ours = train_ppo.new_model(settings, venv, out)
        train_ppo.restore_model(ours, ckpt, out)
        ref = PPO.load(ckpt_path, env=venv, device="cpu")  # the test's own file
    finally:
        venv.close()
    a, b = ours.policy.state_dict(), ref.policy.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    oa, ob = ours.policy.optimizer.state_dict(), ref.policy.optimizer.state_dict()
    assert oa["param_groups"] == ob["param_groups"] and oa["state"].keys() == ob["state"].keys()
    assert all(torch.equal(oa["state"][i][k], ob["state"][i][k]) for i in oa["state"] for k in oa["state"][i])
    assert (ours.num_timesteps, ours._n_updates) == (ref.num_timesteps, ref._n_updates) == (64, 2)
    assert [(e["l"], e["r"]) for e in ours.ep_info_buffer] == [(e["l"], pytest.approx(e["r"], rel=1e-5)) for e in ref.ep_info_buffer]


def test_resume_from_a_crafted_checkpoint_runs_nothing(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    marker = tmp_path / "ran"
    ckpt = out / "checkpoints" / "ppo_64_steps.zip"
    content = entries(ckpt)
    write_zip(ckpt, {**content, "data": hostile_data(content["data"], marker)})  # tensors intact: it resumes
    assert train_ppo.main(_resume(out, 128)) == 0
    assert (out / "checkpoints" / "ppo_128_steps.zip").exists() and not marker.exists()

    crafted = write_zip(out / "checkpoints" / "ppo_999_steps.zip", {"data": hostile_data(content["data"], marker)})
    line = refusal(train_ppo.main, _resume(out, 2000))
    assert str(crafted) in line and "policy.pth" in line
    assert not marker.exists() and not (out / "checkpoints" / "ppo_1000_steps.zip").exists()


@pytest.mark.parametrize("case", ["truncated", "pickled policy.pth", "nan weights", "no optimizer", "counter mismatch"])
def test_resume_from_a_broken_checkpoint_is_one_line(tiny_run, tmp_path, case):
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    ckpt = out / "checkpoints" / "ppo_64_steps.zip"
    content = entries(ckpt)
    if case == "truncated":
        ckpt.write_bytes(ckpt.read_bytes()[:3000])
    elif case == "no optimizer":
        write_zip(ckpt, {k: v for k, v in content.items() if k != "policy.optimizer.pth"})
    elif case == "counter mismatch":
        doc = json.loads(content["data"])
        doc["num_timesteps"] = 32
        write_zip(ckpt, {**content, "data": json.dumps(doc).encode()})
    else:
        write_zip(ckpt, BROKEN[case](content, tmp_path))
    before = sorted(p.name for p in out.rglob("*"))
    line = refusal(train_ppo.main, _resume(out, 128))
    assert str(ckpt) in line and "weights_only" not in line
    assert not (tmp_path / "ran").exists()
    assert not (out / "checkpoints" / "ppo_128_steps.zip").exists() and sorted(p.name for p in out.rglob("*")) == before


def test_resume_with_a_broken_run_record_is_one_line(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    (out / "run.json").write_text("{not json")
    assert "run.json" in refusal(train_ppo.main, _resume(out, 128))


# ---------------------------------------------------------------------- train_ppo arguments
def _gt_one() -> st.SearchStrategy[str]:
    return st.floats(min_value=1.0, exclude_min=True, allow_infinity=False).map(repr)


def _negative() -> st.SearchStrategy[str]:
    return st.one_of(st.floats(max_value=-1e-9).map(repr), st.sampled_from(["nan", "inf"]), not_a_number())


BAD_ARGUMENTS = {
    "timesteps": ints_below(1),
    "envs": ints_below(1),
    "seed": ints_below(0),
    "checkpoint-freq": ints_below(1),
    "n-steps": ints_below(2),
    "batch-size": ints_below(2),
    "n-epochs": ints_below(1),
    "learning-rate": bad_positive_floats(),
    "gamma": st.one_of(bad_positive_floats(), _gt_one()),
    "gae-lambda": st.one_of(_negative(), _gt_one()),
    "clip-range": bad_positive_floats(),
    "ent-coef": _negative(),
    "vf-coef": _negative(),
    "max-grad-norm": bad_positive_floats(),
    "net-arch": st.one_of(not_a_number(), st.sampled_from(["0", "256,0", "256,-1", ",", "1.5,2", "a,b"])),
    "eval-freq": ints_below(0),
    "eval-episodes": ints_below(1),
}


@pytest.mark.parametrize("name", sorted(BAD_ARGUMENTS))
@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_bad_numeric_argument_is_one_line_naming_it(tmp_path_factory, name, data):
    value = data.draw(BAD_ARGUMENTS[name], label=name)
    out = tmp_path_factory.mktemp("args") / "run"
    argv = ["--out", str(out), f"--{name}", value]
    if name != "timesteps":
        argv += ["--timesteps", "64"]
    line = refusal(train_ppo.main, argv)
    assert f"argument --{name}" in line and line.startswith("error: ")
    assert not out.exists()


def test_seed_past_numpys_limit_is_refused(tmp_path):
    line = refusal(train_ppo.main, ["--out", str(tmp_path / "run"), "--timesteps", "10", f"--seed={2**32 - 5}"])
    assert "--seed" in line and not (tmp_path / "run").exists()


def test_train_command_is_the_makefiles():
    recipe = next(line.strip() for line in (ROOT / "Makefile").read_text().splitlines() if "lanechange.train_ppo" in line)
    assert recipe.replace("$(PY)", "python") == TRAIN_COMMAND == SHIPPED.command()
    assert "--timesteps 400000" in TRAIN_COMMAND
    root = ROOT
    for doc in ("README.md", "docs/method.md"):
        assert TRAIN_COMMAND in (root / doc).read_text(), doc
