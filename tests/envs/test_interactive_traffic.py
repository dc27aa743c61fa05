"""Interactive traffic: driver styles, yielding to an indicating vehicle, and the cut-in, lane-drop, braking
and interactive families (envs.vehicles, envs.scenarios)."""

import hashlib

import numpy as np
import pytest

from agents import make_agent, normalize_continuous
from envs import make_env
from envs.scene_extraction import LANE_END_RANGE, LANE_END_STOP_RANGE, lane_end_limit, scene_from_env
from envs.vehicles import DriverStyle, StyledVehicle, TrafficVehicle

NEW = ["cut-in", "lane-drop", "braking", "interactive"]
DT = 0.1  # s per policy step
FRAME = 0.05  # s per simulation frame


def _style(cooperative: bool) -> DriverStyle:
    return DriverStyle(time_wanted=1.5, politeness=0.0, comfort_acc=3.0, min_acc_gain=0.2, lane_change_delay=1.0, cooperative=cooperative)


def _empty_road(**config):
    """A braking env with its key vehicles taken away: the ego alone on a 3-lane road, all lanes at 25 m/s."""
    env = make_env("braking", {"traffic_density": 0.0, "ego_lane": 1, "speed_limits": [25.0, 25.0, 25.0], **config})
    env.reset(seed=0)
    env.road.vehicles = [env.vehicle]
    env.key_vehicles = []
    return env


# ---------------------------------------------------------------------- yielding
def _beside_an_indicating_ego(cooperative: bool, indicate: bool) -> tuple[list[float], list[float], list[int]]:
    """A vehicle in the left lane 10 m behind the ego, both at 20 m/s; the ego drifts towards it (or not) for 3 s.
    Returns that vehicle's speeds, the longitudinal gap from its front to the ego's rear, and the ego's indicator."""
    env = _empty_road()
    ego = env.vehicle
    v = env.add_traffic(0, -10.0, 0.8, lane_change=False, style=_style(cooperative))  # 0.8 * 25 = the ego's 20 m/s
    env.record_history()
    speeds, gaps, indicating = [], [], []
    for t in range(30):
        steer = -0.01 if indicate and t < 5 else 0.0  # highway-env steering: negative turns left
        _, _, terminated, _, info = env.step(normalize_continuous(env, 0.0, steer))
        assert not terminated and info["lane_index"] == 1  # the ego never leaves its lane: it only indicates
        speeds.append(v.speed)
        gaps.append(ego.position[0] - ego.LENGTH / 2 - (v.position[0] + v.LENGTH / 2))
        indicating.append(info["indicating"])
    return speeds, gaps, indicating


def test_a_cooperative_vehicle_opens_a_gap_for_the_indicating_ego_and_an_assertive_one_does_not():
    speeds, gaps, indicating = _beside_an_indicating_ego(cooperative=True, indicate=True)
    assert indicating[-1] == -1 and sum(i == -1 for i in indicating) >= 20  # the ego indicates left, into the vehicle's lane
    assert speeds[-1] < 20.0 - 3.0 and gaps[-1] > gaps[0] + 5.0  # it slows and the gap in front of it grows

    speeds, gaps, indicating = _beside_an_indicating_ego(cooperative=False, indicate=True)
    assert indicating[-1] == -1
    assert min(speeds) >= 20.0 - 1e-9 and speeds[-1] > 20.5 and gaps[-1] < gaps[0] - 1.0  # it speeds up and closes the gap

    speeds, gaps, indicating = _beside_an_indicating_ego(cooperative=True, indicate=False)
    assert set(indicating) == {0}
    assert max(abs(s - 20.0) for s in speeds) < 0.1  # without the indicator the same vehicle does not yield


def test_a_cooperative_vehicle_yields_to_traffic_that_must_merge_into_its_lane():
    """A vehicle of an ending lane indicates into the lane it merges into; a cooperative vehicle there lets it in."""
    env = make_env("lane-drop", {"traffic_density": 0.0, "ego_lane": 0, "drop_lane": "right", "lane_end_distance": [150.0, 150.0]})
    env.reset(seed=0)
    merger = env.add_traffic(2, 40.0, 0.6, speed=20.0, style=_style(True))  # lane 2 ends at 150 m; 0.6 * 22 m/s
    follower = env.add_traffic(1, 32.0, 20.0 / 26.0, speed=20.0, style=_style(True))  # right beside it, in the merge lane
    env.record_history()
    agent = make_agent("idm")
    for _ in range(80):
        _, _, terminated, _, _ = env.step(agent.act(env, None))
        assert not terminated
    assert env.road.network.lane_end(2) == pytest.approx(150.0)
    assert merger.lane_index[2] == 1 and merger.position[0] > follower.position[0]  # it merged in front of the follower
    assert merger.position[0] + merger.LENGTH / 2 < 150.0 or merger.lane_index[2] != 2


# ---------------------------------------------------------------------- cut-in
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_a_cut_in_enters_the_ego_lane_with_the_drawn_gap(seed):
    """The gap from the ego's front to the cutter's rear at the first step the cutter is in the ego lane is the
    drawn one within 1 m (the ego holds its speed)."""
    env = make_env("cut-in", {"traffic_density": 0.0})
    env.reset(seed=seed)
    ego, cutter = env.vehicle, env.key_vehicles[0]
    lane = env.params["ego_lane"]
    assert cutter.lane_index[2] == env.params["cutter_lane"] != lane and abs(env.params["cutter_lane"] - lane) == 1
    hold = normalize_continuous(env, 0.0, 0.0)
    for _ in range(200):
        env.step(hold)
        if cutter.lane_index[2] == lane:
            break
    assert cutter.lane_index[2] == lane, "the cutter never entered the ego lane"
    gap = cutter.position[0] - cutter.LENGTH / 2 - (ego.position[0] + ego.LENGTH / 2)
    assert gap == pytest.approx(env.params["cut_in_gap"], abs=1.0)


def test_cut_in_gaps_come_from_the_seed_within_the_configured_range():
    env = make_env("cut-in", {"cut_in_gap": [3.0, 6.0]})
    gaps = set()
    for seed in range(6):
        env.reset(seed=seed)
        gaps.add(round(env.params["cut_in_gap"], 6))
    assert len(gaps) == 6 and all(3.0 <= g <= 6.0 for g in gaps)


# ---------------------------------------------------------------------- braking
@pytest.mark.parametrize(("seed", "braker"), [(0, "leader"), (1, "leader"), (2, "beyond"), (3, "beyond")])
def test_a_hard_brake_happens_at_the_drawn_time_with_the_drawn_deceleration(seed, braker):
    env = make_env("braking", {"traffic_density": 0.0, "braker": braker})
    env.reset(seed=seed)
    p = env.params
    leader, beyond = sorted(env.key_vehicles, key=lambda v: v.position[0])
    vehicle = leader if braker == "leader" else beyond
    assert vehicle.script is not None and (leader if braker == "beyond" else beyond).script is None
    agent = make_agent("idm")
    times, speeds = [0.0], [vehicle.speed]
    while times[-1] < p["brake_time"] + 1.0:
        _, _, terminated, _, info = env.step(agent.act(env, None))
        assert not terminated
        times.append(info["time"])
        speeds.append(vehicle.speed)
    decel = -np.diff(speeds) / DT  # over the step that ends at times[1:]
    hard = np.flatnonzero(decel > 0.4 * p["brake_decel"])  # the onset's step brakes for one or both of its two frames
    assert len(hard), "it never braked hard"
    first = hard[0]  # the step from times[first] to times[first + 1]
    # at the drawn time: braking starts at the first simulation frame (1/20 s) at or after it, within that step
    assert times[first] - FRAME - 1e-6 < p["brake_time"] <= times[first + 1] + 1e-6
    assert decel[first] == pytest.approx(p["brake_decel"], abs=1e-6) or decel[first] == pytest.approx(p["brake_decel"] / 2, abs=1e-6)
    assert decel[first + 1] == pytest.approx(p["brake_decel"], abs=1e-6)  # at the drawn deceleration (the first full step)
    assert decel[first + 2] == pytest.approx(p["brake_decel"], abs=1e-6)


# ---------------------------------------------------------------------- lane drop
def _overlapping(vehicles) -> list[tuple]:
    return [
        (a.position.copy(), b.position.copy())
        for i, a in enumerate(vehicles)
        for b in vehicles[i + 1 :]
        if abs(a.position[0] - b.position[0]) < (a.LENGTH + b.LENGTH) / 2 and abs(a.position[1] - b.position[1]) < (a.WIDTH + b.WIDTH) / 2
    ]


@pytest.mark.parametrize("seed", [1, 2, 5, 7])
def test_the_dropped_lane_ends_and_its_vehicles_merge(seed):
    env = make_env("lane-drop", {"traffic_density": 1.5})
    env.reset(seed=seed)
    lane = env.params["dropped_lane"]
    end = env.params["lane_ends"][lane]
    net = env.road.network
    assert net.lane_end(lane) == end and net.get_lane(("0", "1", lane)).end[0] == pytest.approx(end)
    assert all(net.lane_end(k) is None for k in range(net.lanes_count) if k != lane)
    agent = make_agent("idm")
    was_in, merged = set(), set()
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(agent.act(env, None))
        assert not terminated, info
        for v in env.road.vehicles:
            if v.lane_index[2] == lane:
                was_in.add(v)
                assert v.position[0] + v.LENGTH / 2 <= end, "a vehicle is in the dropped lane past its end"
            elif v in was_in:
                merged.add(v)
        assert not _overlapping(env.road.vehicles), "two vehicles overlap"
    assert merged  # some of the vehicles of the dropped lane moved out of it
    stuck = [v for v in env.road.vehicles if v.lane_index[2] == lane and v.position[0] > end - 20.0]
    assert len(stuck) <= 1  # at most one waits at the end for a gap


def test_the_ego_that_drives_past_the_end_of_its_lane_leaves_the_road():
    env = make_env("lane-drop", {"traffic_density": 0.0, "ego_lane": 2, "drop_lane": "right", "lane_end_distance": [100.0, 100.0]})
    env.reset(seed=0)
    hold = normalize_continuous(env, 0.0, 0.0)
    for _ in range(100):
        _, _, terminated, _, info = env.step(hold)
        front = env.vehicle.position[0] + env.vehicle.LENGTH / 2
        assert terminated == (front > 100.0)
        if terminated:
            break
    assert terminated and info["offroad"] and not info["crashed"]


def test_the_scene_shows_an_ending_lane_as_unavailable_and_the_end_of_the_ego_lane_as_a_slowing_lane_and_a_stop_line():
    config = {"traffic_density": 0.0, "drop_lane": "right", "lane_end_distance": [200.0, 200.0]}
    beside = make_env("lane-drop", {**config, "ego_lane": 1})
    beside.reset(seed=0)
    scene = scene_from_env(beside)
    assert scene.lane_mask.tolist() == [[True, True, False]] and not scene.stop_line_mask.item()
    assert not scene.stop_line_lane_only.item()
    assert scene.lane_speed_limit[0].tolist() == [30.0, 26.0, 0.0]
    assert beside.observation_type.observe()[1, 3] == 0.0  # the observation's right lane reads as no lane too

    far = make_env("lane-drop", {**config, "ego_lane": 1, "lane_end_distance": [LANE_END_RANGE + 50.0] * 2})
    far.reset(seed=0)
    assert scene_from_env(far).lane_mask.tolist() == [[True, True, True]]  # an end beyond the range is not shown yet

    for end in (150.0, 80.0):
        inside = make_env("lane-drop", {**config, "ego_lane": 2, "lane_end_distance": [end, end]})
        inside.reset(seed=0)
        scene = scene_from_env(inside)
        ahead = end - 2.5  # from the ego's front
        assert scene.lane_mask.tolist() == [[True, True, False]]  # the current lane stays; there is no lane to its right
        limit = float(scene.lane_speed_limit[0, 1])
        assert limit == pytest.approx(lane_end_limit(22.0, ahead), abs=1e-4) and limit < 22.0 - 1.0  # the adjacent lane is faster
        assert scene.stop_line_mask.item() == scene.signal_red.item() == (ahead <= LANE_END_STOP_RANGE)
        assert scene.stop_line_lane_only.item() == (ahead <= LANE_END_STOP_RANGE)  # it holds the ending lane only
        row = inside.observation_type.observe()[1]
        assert row[2] == pytest.approx(limit / 40.0, abs=1e-5)
        if ahead <= LANE_END_STOP_RANGE:
            assert scene.stop_line[0, 0] == pytest.approx(end, abs=1e-3) and scene.stop_line[0, 1] == pytest.approx(0.0, abs=1e-4)
            assert row[4] == pytest.approx(ahead / 100.0, abs=1e-5) and row[5] == 1.0
        else:
            assert row[4] == 5.0 and row[5] == 0.0
        assert inside.ego_indicating() == -1  # the lane ends within the merge zone: the ego indicates into the merge lane
    assert lane_end_limit(22.0, 300.0) == 22.0 and lane_end_limit(22.0, 5.0) == 0.0


# ---------------------------------------------------------------------- styles and the expert
def test_styles_are_drawn_per_vehicle_from_the_seed_and_only_in_the_interactive_families():
    env = make_env("interactive", {"traffic_density": 1.0})
    env.reset(seed=3)
    styles = [v.style for v in env.road.vehicles if v is not env.vehicle]
    assert len(styles) >= 6 and all(isinstance(v, StyledVehicle) for v in env.road.vehicles if v is not env.vehicle)
    assert len({s.time_wanted for s in styles}) == len(styles) and {s.cooperative for s in styles} == {True, False}
    env.reset(seed=3)
    assert [v.style for v in env.road.vehicles if v is not env.vehicle] == styles
    for v in env.road.vehicles:
        if v is not env.vehicle:
            assert (v.TIME_WANTED, v.POLITENESS, v.COMFORT_ACC_MAX) == (v.style.time_wanted, v.style.politeness, v.style.comfort_acc)

    everyone = make_env("dense", {})
    everyone.reset(seed=3)
    assert all(type(v) is TrafficVehicle for v in everyone.road.vehicles if v is not everyone.vehicle)

    for share, cooperative in ((1.0, {True}), (0.0, {False})):
        env = make_env("lane-drop", {"traffic_density": 2.0, "cooperative_share": share})
        env.reset(seed=0)
        assert {v.cooperative for v in env.road.vehicles if v is not env.vehicle} == cooperative


def test_the_styles_follow_the_idm_overrides_the_user_sets():
    env = make_env("braking", {"idm": {"TIME_WANTED": 1.1}})
    env.reset(seed=0)
    assert {v.TIME_WANTED for v in env.road.vehicles if v is not env.vehicle} == {1.1}


def _stalled_at_standstill(name: str, config: dict) -> set[int]:
    """The lanes the idm ego visits in 8 s, starting at rest 12 m behind a stopped vehicle with the lanes beside it free."""
    env = make_env(name, {"traffic_density": 0.0, "ego_lane": 1, "ego_speed_factor": 0.0, **config})
    env.reset(seed=0)
    env.road.vehicles = [env.vehicle]
    env.add_traffic(1, 12.0, 0.0, speed=0.0, lane_change=False)
    env.record_history()
    agent = make_agent("idm")
    lanes = set()
    for _ in range(80):
        _, _, terminated, _, info = env.step(agent.act(env, None))
        assert not terminated
        lanes.add(info["lane_index"])
    return lanes


def test_the_expert_leaves_a_stalled_lane_from_standstill_in_the_interactive_families_only():
    assert _stalled_at_standstill("braking", {}) - {1}  # MOBIL decides at standstill here
    assert _stalled_at_standstill("stalled", {"stalled_distance": [60.0, 60.0]}) == {1}  # highway-env's MOBIL, unchanged


# ---------------------------------------------------------------------- the families
def _trace(name: str, seed: int, steps: int = 40) -> str:
    env = make_env(name)
    obs, _ = env.reset(seed=seed)
    h = hashlib.sha256(obs.tobytes())
    agent = make_agent("idm")
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(agent.act(env, None))
        h.update(obs.tobytes())
        h.update(np.float64(reward).tobytes())
        h.update(repr(sorted((round(v.position[0], 9), round(v.speed, 9)) for v in env.road.vehicles)).encode())
        if terminated or truncated:
            break
    return h.hexdigest()


@pytest.mark.parametrize("name", NEW)
def test_a_seed_gives_the_same_episode_every_time(name):
    assert _trace(name, 11) == _trace(name, 11)
    assert _trace(name, 11) != _trace(name, 12)


def test_interactive_draws_every_family_with_styled_traffic_throughout():
    env = make_env("interactive")
    families = set()
    for seed in range(40):
        env.reset(seed=seed)
        families.add(env.family)
        assert all(isinstance(v, StyledVehicle) for v in env.road.vehicles if v is not env.vehicle)
    assert families == {"slow_leader", "fast_approach", "dense", "stalled", "signal", "cut_in", "lane_drop", "braking"}


def test_interactive_honours_the_users_speed_limits_traffic_density_and_styles():
    env = make_env("interactive", {"speed_limits": [25.0, 22.0, 19.0], "traffic_density": 0.0, "cooperative_share": 1.0})
    for seed in range(10):
        env.reset(seed=seed)
        assert env.effective_config["speed_limits"] == [25.0, 22.0, 19.0] and env.effective_config["traffic_density"] == 0.0
        assert all(v.cooperative for v in env.road.vehicles if v is not env.vehicle)


@pytest.mark.parametrize(
    ("name", "config", "message"),
    [
        ("cut-in", {"cut_in_gap": [0.5, 3.0]}, "'cut_in_gap' must be [low, high] with low <= high, each a finite number in [1, 40]"),
        ("cut-in", {"cut_in_lane": "up"}, "'cut_in_lane' must be one of ['random', 'left', 'right']"),
        ("lane-drop", {"lane_end_distance": [10.0, 20.0]}, "'lane_end_distance' must be [low, high] with low <= high"),
        ("braking", {"brake_decel": [5.0, 50.0]}, "'brake_decel' must be [low, high] with low <= high, each a finite number in [1, 10]"),
        ("braking", {"braker": "all"}, "'braker' must be one of ['random', 'leader', 'beyond']"),
        ("interactive", {"cooperative_share": 1.5}, "'cooperative_share' must be a finite number in [0, 1] (got 1.5)"),
        ("interactive", {"style_time_wanted": [2.0, 1.0]}, "'style_time_wanted' must be [low, high] with low <= high"),
        ("interactive", {"cut_in_gap": [3.0, 4.0]}, "interactive uses each family's own keys at that family's defaults"),
        ("dense", {"cooperative_share": 0.5}, "unknown scenario config key(s) ['cooperative_share']"),
    ],
)
def test_the_new_keys_are_checked_and_the_old_families_do_not_have_them(name, config, message):
    from lanechange.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        make_env(name, config)
    assert message in str(err.value)


def test_the_safety_index_agents_are_the_leader_and_while_indicating_the_target_lane_leader_and_follower():
    env = _empty_road()
    ego = env.vehicle
    lead = env.add_traffic(1, 30.0, 0.8, lane_change=False)  # same lane, 30 m ahead (centres)
    left_ahead = env.add_traffic(0, 15.0, 0.8, lane_change=False)
    left_behind = env.add_traffic(0, -12.0, 0.8, lane_change=False)
    env.add_traffic(2, 8.0, 0.8, lane_change=False)  # the right lane: never relevant while indicating left
    env.record_history()

    def bumper(a, b):
        return abs(a.position[0] - b.position[0]) - (a.LENGTH + b.LENGTH) / 2

    _, _, _, _, info = env.step(normalize_continuous(env, 0.0, 0.0))
    assert info["indicating"] == 0 and info["relevant_gaps_m"] == pytest.approx([bumper(lead, ego)])
    for _ in range(5):
        _, _, _, _, info = env.step(normalize_continuous(env, 0.0, -0.01))  # drift left
    assert info["indicating"] == -1 and info["lane_index"] == 1
    assert sorted(info["relevant_gaps_m"]) == pytest.approx(sorted([bumper(lead, ego), bumper(left_ahead, ego), bumper(left_behind, ego)]))
