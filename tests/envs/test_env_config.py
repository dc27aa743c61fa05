"""Scenario config validation and the env's action checks; valid configurations simulate as before."""

import functools
import hashlib
import json

import numpy as np
import pytest
from cli_checks import refusal
from highway_env.vehicle.kinematics import Vehicle
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import normalize_continuous
from envs import ENV_CLASSES, SCENARIOS, LaneChangeEnv, make_env
from envs.config import COMMON_RULES, MAX_DURATION, Choice, Fields, LaneIndex, MultipleOf, Number, OrNone, Range, SpeedLimits
from envs.road import ROAD_LENGTH, ROAD_START
from envs.scenarios import FAMILIES
from lanechange.errors import ActionError, ConfigError

# sha256 (first 16 hex digits) of the first 15 steps (observations rounded to 1e-5, rewards to 1e-6)
# at a constant zero action: what these valid configurations simulate, which no config check may change
# (where the traces come from: docs/inputs.md, "Scenario configs and actions").
REFERENCE_TRACES = {
    ("slow-leader", 0, "{}"): "0256f11869607951",
    ("slow-leader", 1, "{}"): "0dbe175b1f34eebc",
    ("slow-leader", 2, "{}"): "7206c392786813b4",
    ("slow-leader", 3, "{}"): "bbb9a9d92d9e9e83",
    ("fast-approach", 0, "{}"): "0bad177105895975",
    ("fast-approach", 1, "{}"): "abfaf48b9c734b49",
    ("fast-approach", 2, "{}"): "912352794291a2f5",
    ("fast-approach", 3, "{}"): "2a98e35692cceedd",
    ("dense", 0, "{}"): "e6d056a9df1208b5",
    ("dense", 1, "{}"): "a09f3e41a3191f41",
    ("dense", 2, "{}"): "33b59f451b90d60b",
    ("dense", 3, "{}"): "7ef8280dfd38e011",
    ("stalled", 0, "{}"): "f721f4dd7806aa20",
    ("stalled", 1, "{}"): "00a1f7d649388b9c",
    ("stalled", 2, "{}"): "bdb697fec50c6f3e",
    ("stalled", 3, "{}"): "98b67d3cf0eb84fc",
    ("signal", 0, "{}"): "285b92849b631967",
    ("signal", 1, "{}"): "bf8a56edf1c05f21",
    ("signal", 2, "{}"): "b5319e51b71b6663",
    ("signal", 3, "{}"): "52ca8c63743710b7",
    ("mixed", 0, "{}"): "82017a6e23277873",  # mixed draws slow_leader
    ("mixed", 1, "{}"): "885ae69f3f0bbde9",  # stalled
    ("mixed", 2, "{}"): "8dd6f3eac818e22f",
    ("mixed", 3, "{}"): "e1845a604bacf142",  # fast_approach
    ("mixed", 4, "{}"): "a5610b0aa6564d57",  # dense
    ("mixed", 5, "{}"): "236ff4364d76ff12",
    ("mixed", 12, "{}"): "f28e99fa94f7ea61",  # signal
    ("mixed", 13, "{}"): "766a2d0c9c35b54c",
    ("mixed", 5, '{"lanes_count": 4}'): "aad57b29bd716c60",
    ("mixed", 5, '{"action_type": "discrete"}'): "614a354bfdf3c4b6",
    ("slow-leader", 5, '{"adjacent": "blocked", "ego_lane": 1}'): "f63bb03409e88abb",
    ("signal", 5, '{"signal": {"position": 100.0, "red": 100.0, "green": 10.0}}'): "9e3435bd08ffa7d4",
}


def _trace(name: str, config: dict, seed: int, steps: int = 15) -> str:
    env = make_env(name, config)
    obs, _ = env.reset(seed=seed)
    h = hashlib.sha256(np.round(obs.astype(np.float64), 5).tobytes())
    action = normalize_continuous(env, 0.0, 0.0) if env.config["action_type"] == "continuous" else 1
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(action)
        h.update(np.round(obs.astype(np.float64), 5).tobytes())
        h.update(np.float64(round(reward, 6)).tobytes())
        if terminated or truncated:
            break
    return h.hexdigest()[:16]


@pytest.mark.parametrize(("name", "seed", "config"), list(REFERENCE_TRACES))
def test_valid_configs_simulate_exactly_as_before(name, seed, config):
    assert _trace(name, json.loads(config), seed) == REFERENCE_TRACES[(name, seed, config)]


# ---------------------------------------------------------------------- refusals the issue listed
NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("name", "config", "message"),
    [
        ("dense", {"ego_speed_factor": "abc"}, "'ego_speed_factor' must be a finite number in [0, 1.5] (got 'abc')"),
        ("dense", {"observation_vehicles": -1}, "'observation_vehicles' must be an integer from 0 to 50 (got -1)"),
        ("dense", {"screen_width": -100}, "'screen_width' must be an integer from 64 to 4096 (got -100)"),
        ("dense", {"idm": {"TIME_WANTED": "1.2"}}, "'idm.TIME_WANTED' must be a finite number in [0, 10] (got '1.2')"),
        ("dense", {"ego_idm": {"COMFORT_ACC_MIN": 1.0}}, "'ego_idm.COMFORT_ACC_MIN' must be a finite number in [-10, 0) (got 1.0)"),
        ("dense", {"idm": {"DELTA": NAN}}, "'idm.DELTA' must be a finite number in (0, 10] (got nan)"),
        ("dense", {"idm": {"GAP": 1.0}}, "'idm' has unknown field(s) ['GAP']; valid: ['ACC_MAX'"),
        ("dense", {"collision_penalty": "x"}, "'collision_penalty' must be a finite number in [-1000, 0] (got 'x')"),
        ("dense", {"speeding_penalty": NAN}, "'speeding_penalty' must be a finite number in [-1000, 0] (got nan)"),
        ("dense", {"red_light_penalty": True}, "'red_light_penalty' must be a finite number in [-1000, 0] (got True)"),
        ("dense", {"duration": INF}, "'duration' must be a finite number in (0, 400] (got inf)"),
        ("dense", {"duration": 0}, "'duration' must be a finite number in (0, 400] (got 0)"),
        ("dense", {"lanes_count": True}, "'lanes_count' must be an integer from 2 to 5 (got True)"),
        ("dense", {"ego_lane": True}, "'ego_lane' must be None (drawn from the seed) or an integer from 0 to 2 (got True)"),
        ("dense", {"lanes_count": 2, "ego_lane": 2}, "'ego_lane' must be None (drawn from the seed) or an integer from 0 to 1 (got 2)"),
        ("dense", {"speed_limits": [30, NAN, 20]}, "'speed_limits' must hold speeds in m/s, each a finite number in [1, 40]"),
        ("dense", {"speed_limits": [30, 5e-324, 20]}, "'speed_limits' must hold speeds in m/s, each a finite number in [1, 40]"),
        ("dense", {"traffic_speed_factor": [0.9, 0.5]}, "'traffic_speed_factor' must be [low, high] with low <= high"),
        ("dense", {"acceleration_range": [1.0, 4.0]}, "'acceleration_range' must be [low, high] with low < 0 < high"),
        (
            "dense",
            {"steering_range": [-0.5, INF]},
            "'steering_range' must be [low, high] with low < 0 < high, each a finite number in [-1, 1]",
        ),
        ("dense", {"simulation_frequency": 25}, "'simulation_frequency' must be a positive multiple of policy_frequency (10)"),
        ("dense", {"policy_frequency": 2.5}, "'policy_frequency' must be an integer from 1 to 50 (got 2.5)"),
        ("dense", {"window_ahead": 1e9}, "'window_ahead' must be a finite number in [120, 500]"),
        ("dense", {"traffic_density": -1}, "'traffic_density' must be a finite number in [0, 5] (got -1)"),
        (
            "dense",
            {"signal": {"position": 100, "red": 10, "green": 10, "offset": "2"}},
            "'signal.offset' must be a finite number in [0, 600]",
        ),
        ("dense", {"signal": {"position": 100, "red": 0, "green": 10}}, "'signal.red' must be a finite number in [1, 300] (got 0)"),
        ("dense", {"signal": {"position": 100, "green": 10}}, "'signal' needs the field 'red'"),
        ("dense", {"signal": {"position": 100, "red": 5, "green": 5, "phase": 1}}, "'signal' has unknown field(s) ['phase']"),
        ("slow-leader", {"leader_gap": [0, 0]}, "'leader_gap' must be [low, high] with low <= high, each a finite number in [25, 140]"),
        (
            "slow-leader",
            {"leader_speed_factor": [-1.0, 0.5]},
            "'leader_speed_factor' must be [low, high] with low <= high, each a finite number in [0.3, 1]",
        ),
        ("slow-leader", {"adjacent": "empty"}, "'adjacent' must be one of ['random', 'free', 'partly', 'blocked'] (got 'empty')"),
        ("fast-approach", {"leader_gap": [0, 0]}, "'leader_gap' must be [low, high]"),
        (
            "fast-approach",
            {"approach_gap": [10, 400]},
            "'approach_gap' must be [low, high] with low <= high, each a finite number in [5, 40]",
        ),
        (
            "stalled",
            {"stalled_distance": [5, 10]},
            "'stalled_distance' must be [low, high] with low <= high, each a finite number in [60, 150]",
        ),
        (
            "signal",
            {"signal_red": [0, 0], "signal_green": [0, 0]},
            "'signal_red' must be [low, high] with low <= high, each a finite number in [1, 300]",
        ),
        ("signal", {"signal_green": [1, 2]}, "'signal_green' must be [low, high] with low <= high, each a finite number in [4, 300]"),
        (
            "signal",
            {"signal": {"position": 100, "red": 5, "green": 5}, "signal_red": [8, 9]},
            "['signal_red'] are not used when 'signal' is given",
        ),
        ("mixed", {"traffic_density": "x"}, "'traffic_density' must be None (drawn per seed) or a finite number in [0, 5] (got 'x')"),
        ("mixed", {"speed_limits": [30, 20]}, "'speed_limits' must be None (drawn per seed) or a list of 3 speeds, one per lane"),
        ("mixed", {"leader_gap": [30, 40]}, "mixed uses each family's own keys at that family's defaults"),
    ],
)
def test_bad_values_are_refused_naming_the_key_and_the_valid_range(name, config, message):
    with pytest.raises(ConfigError) as err:
        make_env(name, config)
    assert message in str(err.value)
    assert str(err.value).startswith("scenario config key") or "unknown scenario config key" in str(err.value)


def test_the_longest_episode_cannot_reach_the_end_of_the_road():
    assert MAX_DURATION * Vehicle.MAX_SPEED < ROAD_START + ROAD_LENGTH
    env = make_env("dense", {"duration": MAX_DURATION})
    assert env.config["duration"] == MAX_DURATION


# ---------------------------------------------------------------------- family ranges at their bounds
FULL_BRAKE = (-6.0, 0.0)


def _run(name: str, config: dict, physical: tuple[float, float], steps: int, seed: int = 0) -> tuple[LaneChangeEnv, list[dict]]:
    env = make_env(name, {"traffic_density": 0.0, "ego_lane": 0, **config})
    env.reset(seed=seed)
    action = normalize_continuous(env, *physical)
    infos = []
    for _ in range(steps):
        _, _, terminated, _, info = env.step(action)
        infos.append(info)
        if terminated:
            break
    return env, infos


@pytest.mark.parametrize(
    ("name", "config"),
    [
        ("slow-leader", {"leader_gap": [25, 25], "leader_speed_factor": [0.3, 0.3], "adjacent": "blocked"}),
        ("fast-approach", {"leader_gap": [25, 25], "leader_speed_factor": [0.3, 0.3]}),
        ("stalled", {"stalled_distance": [60, 60]}),
    ],
)
def test_the_closest_key_vehicle_leaves_room_to_stop(name, config):
    env, infos = _run(name, config, FULL_BRAKE, 80)
    assert not any(i["crashed"] for i in infos) and infos[-1]["speed"] < 0.1 and len(infos) == 80
    env, infos = _run(name, config, (0.0, 0.0), 80)  # and the scene is a real one: holding speed crashes
    assert infos[-1]["crashed"]


def test_the_closest_red_light_leaves_room_to_stop():
    _, infos = _run("signal", {"signal": {"position": 60, "red": 300, "green": 10}}, FULL_BRAKE, 80)
    assert not any(i["red_light_violation"] for i in infos) and infos[-1]["distance_to_stop_line"] > 0
    _, infos = _run("signal", {"signal": {"position": 60, "red": 300, "green": 10}}, (0.0, 0.0), 80)
    assert sum(i["red_light_violation"] for i in infos) == 1


@pytest.mark.parametrize(
    ("name", "config"),
    [
        ("slow-leader", {"leader_gap": [140, 140], "leader_speed_factor": [1.0, 1.0], "window_ahead": 120}),
        ("fast-approach", {"leader_gap": [140, 140], "approach_gap": [40, 40], "window_ahead": 120, "window_behind": 40}),
        ("stalled", {"stalled_distance": [150, 150], "window_ahead": 120}),
    ],
)
def test_the_farthest_key_vehicles_start_inside_the_traffic_window(name, config):
    env, _ = _run(name, config, (0.0, 0.0), 5)
    assert env.key_vehicles and all(v in env.road.vehicles for v in env.key_vehicles)


# ---------------------------------------------------------------------- mixed honours the user's keys
def test_mixed_honours_the_users_speed_limits_and_traffic_density():
    drawn, fixed = make_env("mixed"), make_env("mixed", {"speed_limits": [25.0, 22.0, 19.0], "traffic_density": 0.0, "ego_lane": 1})
    families = set()
    for seed in range(14):
        drawn.reset(seed=seed)
        fixed.reset(seed=seed)
        assert fixed.family == drawn.family  # the same family per seed, and its own draws
        assert fixed.effective_config["speed_limits"] == [25.0, 22.0, 19.0] and fixed.effective_config["traffic_density"] == 0.0
        assert fixed.params.get("stalled_distance") == drawn.params.get("stalled_distance")
        assert fixed.params["ego_lane"] == 1
        families.add(fixed.family)
        if fixed.family == "dense":
            assert fixed.road.vehicles == [fixed.vehicle]  # no background traffic
        net = fixed.road.network
        assert [net.get_lane(("0", "1", k)).speed_limit for k in range(3)] == [25.0, 22.0, 19.0]
    assert families == {"slow_leader", "fast_approach", "dense", "stalled", "signal"}
    assert drawn.config["speed_limits"] is None and drawn.config["traffic_density"] is None  # drawn per seed


# ---------------------------------------------------------------------- actions
def _stepped(action, config: dict | None = None):
    env = make_env("dense", config or {})
    env.reset(seed=4)
    obs, reward, *_ = env.step(action)
    return obs, reward


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ([NAN, 0.0], "is not finite"),
        (np.array([0.0, INF], dtype=np.float32), "is not finite"),
        ([0.0, 0.0, 0.0], "is not in the continuous action space"),
        (np.zeros((1, 2)), "is not in the continuous action space"),
        (0.5, "is not in the continuous action space"),
        (None, "is not in the continuous action space"),
        ("ab", "is not in the continuous action space"),
        ([True, False], "is not in the continuous action space"),
        ([[0.0], 1.0], "is not in the continuous action space"),
        ([2.0, 0.0], "is outside the action space"),
        ([0.0, -1.001], "is outside the action space"),
    ],
)
def test_a_bad_continuous_action_is_refused_and_the_env_stays_usable(bad, message):
    env = make_env("dense")
    env.reset(seed=4)
    time, x = env.time, env.vehicle.position[0]
    with pytest.raises(ActionError) as err:
        env.step(bad)
    assert message in str(err.value) and "shape (2,)" in str(err.value) and "[-1, 1]" in str(err.value)
    assert env.time == time and env.vehicle.position[0] == x
    good = np.array([0.5, 0.0], dtype=np.float32)
    obs, reward, *_ = env.step(good)
    expected_obs, expected_reward = _stepped(good)
    assert np.array_equal(obs, expected_obs) and reward == expected_reward


def test_a_continuous_action_within_rounding_of_the_bounds_is_clipped_as_highway_env_does():
    obs, reward = _stepped(np.array([1.0 + 1e-6, -1.0 - 1e-6]))
    expected_obs, expected_reward = _stepped(np.array([1.0, -1.0]))
    assert np.array_equal(obs, expected_obs) and reward == expected_reward


@pytest.mark.parametrize("bad", [7, -1, 1.0, True, np.bool_(True), "1", None, np.array([1]), np.array(1.0), [1]])
def test_a_bad_discrete_action_is_refused_and_the_env_stays_usable(bad):
    env = make_env("dense", {"action_type": "discrete"})
    env.reset(seed=4)
    time = env.time
    with pytest.raises(ActionError, match=r"must be an integer from 0 to 4 \(0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER\)"):
        env.step(bad)
    assert env.time == time
    obs, reward, *_ = env.step(np.int64(3))
    expected_obs, expected_reward = _stepped(3, {"action_type": "discrete"})
    assert np.array_equal(obs, expected_obs) and reward == expected_reward


@pytest.mark.parametrize("good", [1, np.int64(1), np.int32(1), np.array(1), np.uint8(1)])
def test_integer_discrete_actions_of_any_integer_type_are_taken(good):
    obs, reward = _stepped(good, {"action_type": "discrete"})
    expected_obs, expected_reward = _stepped(1, {"action_type": "discrete"})
    assert np.array_equal(obs, expected_obs) and reward == expected_reward


# ---------------------------------------------------------------------- properties over the rule table
def _table(name: str) -> dict:
    """The checks of scenario ``name``'s keys, in the order validate_config applies them."""
    return {**COMMON_RULES, **FAMILIES[SCENARIOS[name][1]].rules}


def _not_a_list() -> st.SearchStrategy:
    return st.one_of(
        st.none(), st.booleans(), st.text(max_size=4), st.integers(-5, 5), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2)
    )


def _bad_number(rule: Number) -> st.SearchStrategy:
    """Values ``rule`` refuses by construction: other types, bools, NaN/inf, values beyond its ends (and floats for an integer)."""
    low_out = st.floats(max_value=rule.low, exclude_max=not rule.low_open, min_value=-1e12)
    high_out = st.floats(min_value=rule.high, exclude_min=not rule.high_open, max_value=1e12)
    bad = [
        st.none(),
        st.booleans(),
        st.text(max_size=4),
        st.lists(st.integers(), max_size=2),
        st.sampled_from([NAN, INF, -INF]),
        low_out,
        high_out,
    ]
    if rule.integer:
        bad += [st.floats(rule.low, rule.high), st.integers(max_value=int(rule.low) - 1), st.integers(min_value=int(rule.high) + 1)]
    return st.one_of(bad)


def _bad(rule, defaults: dict) -> st.SearchStrategy[tuple[str, object]]:
    """(nested field suffix, value) pairs that ``rule`` refuses by construction."""
    whole = functools.partial(st.tuples, st.just(""))
    if isinstance(rule, Number):
        return whole(_bad_number(rule))
    if isinstance(rule, Range):
        b = rule.bounds
        good = st.floats(b.low, b.high, exclude_min=b.low_open, exclude_max=b.high_open)
        pairs = st.tuples(good, good).filter(lambda p: p[0] != p[1])
        reversed_pairs = pairs.map(lambda p: [max(p), min(p)])
        bad = [_not_a_list(), st.lists(good, max_size=1), st.lists(good, min_size=3, max_size=4), reversed_pairs]
        bad += [st.tuples(_bad_number(b), good).map(list), st.tuples(good, _bad_number(b)).map(list)]
        if rule.around_zero:  # both ends on one side of zero
            bad += [pairs.map(lambda p: sorted(abs(v) + 1e-3 for v in p)), pairs.map(lambda p: sorted(-abs(v) - 1e-3 for v in p))]
        return whole(st.one_of(bad))
    if isinstance(rule, Choice):
        return whole(st.one_of(st.text(max_size=8).filter(lambda v: v not in rule.options), st.none(), st.integers(), st.booleans()))
    if isinstance(rule, OrNone):
        return _bad(rule.check, defaults).filter(lambda fv: fv[1] is not None)
    if isinstance(rule, Fields):
        filled = {k: 100.0 for k in rule.required}  # position, red, green of a signal
        field_values = st.sampled_from(list(rule.rules)).flatmap(
            lambda f: _bad(rule.rules[f], defaults).map(lambda fv, f=f: (f"{f}{fv[0]}", {**filled, f: fv[1]}))
        )
        unknown = st.text(min_size=1, max_size=5).filter(lambda k: k not in rule.rules).map(lambda k: ("", {**filled, k: 1.0}))
        return st.one_of(
            whole(_not_a_list().filter(lambda v: not isinstance(v, dict))), unknown, field_values.map(lambda fv: (f".{fv[0]}", fv[1]))
        )
    if isinstance(rule, SpeedLimits):
        n = defaults["lanes_count"]
        good = st.floats(1.0, 40.0)
        wrong_length = st.lists(good, max_size=6).filter(lambda v: len(v) != n)
        bad_element = st.tuples(st.lists(good, min_size=n - 1, max_size=n - 1), _bad_number(rule.bounds)).map(lambda p: [*p[0], p[1]])
        return whole(st.one_of(_not_a_list().filter(lambda v: v is not None), wrong_length, bad_element))
    if isinstance(rule, LaneIndex):
        return whole(_bad_number(Number(0, defaults["lanes_count"] - 1, integer=True)).filter(lambda v: v is not None))
    if isinstance(rule, MultipleOf):
        of = defaults[rule.of]
        return whole(st.one_of(_bad_number(rule.check), st.integers(1, 100).filter(lambda v: v % of != 0)))
    raise AssertionError(f"no invalid values for {rule!r}")


# every common key (checked on dense, and again on mixed where it replaces a check), and every family key on its family
KEYS = [("dense", k) for k in COMMON_RULES] + [
    (name, k) for name, (_, family) in SCENARIOS.items() for k in FAMILIES[family].rules if name != "dense"
]


@pytest.mark.parametrize(("name", "key"), KEYS)
@settings(max_examples=12, deadline=None)
@given(data=st.data())
def test_every_key_refuses_values_that_are_invalid_by_construction(name, key, data):
    suffix, value = data.draw(_bad(_table(name)[key], ENV_CLASSES[name].user_defaults()))
    with pytest.raises(ConfigError) as err:
        make_env(name, {key: value})
    assert str(err.value).startswith(f"scenario config key '{key}{suffix}' "), str(err.value)


def _good(rule, cfg: dict) -> st.SearchStrategy:
    """Values ``rule`` accepts, given the keys checked before it (``cfg``)."""
    if isinstance(rule, Number):
        if rule.integer:
            return st.integers(int(rule.low), int(rule.high))
        return st.floats(rule.low, rule.high, exclude_min=rule.low_open, exclude_max=rule.high_open)
    if isinstance(rule, Range):
        b = rule.bounds
        if rule.around_zero:
            return st.tuples(st.floats(b.low, 0.0, exclude_max=True), st.floats(0.0, b.high, exclude_min=True)).map(list)
        return st.tuples(_good(b, cfg), _good(b, cfg)).map(sorted)
    if isinstance(rule, Choice):
        return st.sampled_from(rule.options)
    if isinstance(rule, OrNone):
        return st.one_of(st.none(), _good(rule.check, cfg))
    if isinstance(rule, Fields):
        required = {k: _good(rule.rules[k], cfg) for k in rule.required}
        optional = {k: _good(r, cfg) for k, r in rule.rules.items() if k not in rule.required}
        return st.fixed_dictionaries(required, optional=optional)
    if isinstance(rule, SpeedLimits):
        n = cfg["lanes_count"]
        return st.one_of(st.none(), st.lists(_good(rule.bounds, cfg), min_size=n, max_size=n))
    if isinstance(rule, LaneIndex):
        return st.integers(0, cfg["lanes_count"] - 1)
    if isinstance(rule, MultipleOf):  # every multiple is valid; up to 3 frames per step keeps the test fast
        of = cfg[rule.of]
        return st.integers(1, min(3, int(rule.check.high) // of)).map(lambda k: k * of)
    raise AssertionError(f"no valid values for {rule!r}")


@st.composite
def _good_configs(draw) -> tuple[str, dict]:
    name = draw(st.sampled_from(list(SCENARIOS)))
    cfg = ENV_CLASSES[name].user_defaults()
    config = {}
    for key, rule in _table(name).items():
        if key.startswith("signal_") and config.get("signal") is not None:
            continue  # a given signal makes these unused (refused with it)
        if draw(st.booleans()) or (key == "simulation_frequency" and "policy_frequency" in config):
            cfg[key] = config[key] = draw(_good(rule, cfg))
    return name, config


@settings(max_examples=25, deadline=None)
@given(case=_good_configs(), seed=st.integers(0, 2**31 - 1))
def test_every_valid_config_builds_an_env_that_resets_and_steps(case, seed):
    name, config = case
    env = make_env(name, config)
    obs, _ = env.reset(seed=seed)
    assert env.observation_space.contains(obs)
    action = 1 if env.config["action_type"] == "discrete" else np.zeros(2, dtype=np.float32)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs) and np.isfinite(reward) and np.isfinite(info["speed"])
        if terminated or truncated:
            break


def test_every_key_of_every_scenario_has_a_check():
    for name, cls in ENV_CLASSES.items():
        assert set(cls.user_defaults()) == set(_table(name)), name


@pytest.mark.parametrize(
    ("config", "key"),
    [
        ('{"duration": Infinity}', "'duration'"),
        ('{"collision_penalty": NaN}', "'collision_penalty'"),
        ('{"idm": {"TIME_WANTED": "1"}}', "'idm.TIME_WANTED'"),
        ('{"speed_limits": [30, 25]}', "'speed_limits'"),
    ],
)
def test_a_cli_refuses_a_bad_scenario_config_in_one_line_before_any_work(tmp_path, config, key):
    from lanechange import datagen

    out = tmp_path / "data"
    line = refusal(datagen.main, ["--scenario", "mixed", "--episodes", "1", "--out", str(out), "--scenario-config", config])
    assert line.startswith(f"error: scenario config key {key} ") and not out.exists()
