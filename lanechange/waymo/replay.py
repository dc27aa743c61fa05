"""Log-replay closed loop on WOMD scenarios: the ego driven by an agent, every other agent replaying its log.

An episode is a scenario. From the first step with 20 steps of history (19) to the scenario's last
step, the ego's Scene is built at each step as the conversion builds it (lanechange.waymo.convert.
scene_at, with the ego's own simulated history), the agent plans on it, and the first control of
its plan drives the ego through the shared bicycle model (lanechange.dynamics.step) at 10 Hz. The
other agents follow their logs, whatever the ego does.

Agents: any agent that plans on a Scene batch (difflane and its variants, il, il-opt: their
``plan(scene)``), and ``idm``, the baseline on replayed traffic: IDM car following (highway-env's
parameters) behind the nearest vehicle or red stop line ahead in the current lane, toward the
lane's speed limit, steering by pure pursuit along the current lane's centreline, with MOBIL lane
changes (politeness 0) onto the side lanes of the Scene.

Metrics per episode (keys of lanechange.metrics where they mean the same):
    collision            the ego's footprint (the SDC's logged size) overlaps a logged agent's
                         (vehicles, pedestrians, cyclists; oriented boxes); the episode ends
    offroad              the ego is farther than ``off_route_m`` from the logged route (the SDC's
                         logged positions), or no lane matches it; the episode ends
    progress_m           arc length gained along the logged route
    progress_ratio       that, over the logged SDC's progress over the same steps
    red_light_violation  the ego crosses a signal's stop point in a stop state (STOP_STATES)
    speed_mps, acc_mps2, lat_acc_mps2, jerk_mps3   means of |v|, |a|, |v^2 tan(delta) / L|, |da/dt|
    speeding_rate        share of steps more than 1 m/s over the current lane's limit
    safety_index         lanechange.metrics.safety_index with the leader in the current lane as the relevant agent
    lane_changes         changes of the current lane to a former side lane
    log_err_{1,3,5}s     distance to the logged SDC 1, 3 and 5 s after the start
    completed            no collision and no off-route; solver_failures: plans that failed
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lanechange.dynamics import WHEELBASE, step
from lanechange.metrics import safety_index, step_safety_index
from lanechange.plan_checks import box_corners
from lanechange.plan_checks import boxes_overlap as corners_overlap
from lanechange.scene import DT, HISTORY_STEPS, Scene
from lanechange.waymo.convert import STOP_STATES, EgoPast, Prepared, as_float32, prepare, scene_at

OFF_ROUTE_M = 5.0
ACC_RANGE = (-8.0, 6.0)  # m/s^2 applied to the ego
MAX_STEER = 0.6  # rad
FALLBACK_DECEL = -5.0  # m/s^2 when a plan fails
SPEEDING_MARGIN = 1.0  # m/s
RED_LIGHT_LATERAL = 2.5  # m from a stop point within which crossing it counts
LOG_ERR_S = (1.0, 3.0, 5.0)


# ---------------------------------------------------------------------- geometry
def boxes_overlap(c1: np.ndarray, h1: float, size1: np.ndarray, c2: np.ndarray, h2: np.ndarray, size2: np.ndarray) -> np.ndarray:
    """(N,) bool: the box at c1 (heading h1, (length, width) size1) overlaps each box (c2 (N, 2),
    h2 (N,), size2 (N, 2)): :func:`lanechange.plan_checks.boxes_overlap` on their corners, in float64
    (boxes that only touch do not overlap)."""
    if not len(c2):
        return np.zeros(0, dtype=bool)
    f64 = torch.float64
    pose1 = torch.tensor([float(c1[0]), float(c1[1]), float(h1)], dtype=f64)
    pose2 = torch.as_tensor(np.column_stack((np.asarray(c2, dtype=np.float64), np.asarray(h2, dtype=np.float64))))
    ego = box_corners(pose1, torch.as_tensor(np.asarray(size1, dtype=np.float64)))
    others = box_corners(pose2, torch.as_tensor(np.asarray(size2, dtype=np.float64)))
    return corners_overlap(ego[None], others).numpy()


def _route_arc(route: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(arc length of p's projection on the route polyline, distance to it); the route's first and
    last segments are extended as straight lines (the ego may drive on past the logged end)."""
    if len(route) < 2:
        return 0.0, float(np.hypot(*(p - route[0]))) if len(route) else 0.0
    a, d = route[:-1], np.diff(route, axis=0)
    rel = p - a
    t = (rel * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)
    low = np.zeros_like(t)
    high = np.ones_like(t)
    low[0], high[-1] = -np.inf, np.inf
    t = np.clip(t, low, high)
    dist = np.hypot(*(rel - t[:, None] * d).T)
    k = int(np.argmin(dist))
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*d.T))))
    return float(cum[k] + t[k] * np.hypot(*d[k])), float(dist[k])


# ---------------------------------------------------------------------- policies
Policy = Callable[[Scene], tuple[float, float, bool]]  # Scene (batch of 1) -> (a, delta, failed)

IDM = {"acc_max": 6.0, "comfort_acc": 3.0, "comfort_dec": 5.0, "distance": 10.0, "time": 1.5, "delta": 4.0}
MOBIL_GAIN = 0.2  # m/s^2
MOBIL_MAX_BRAKING = 2.0  # m/s^2 imposed on the new follower


def idm_acceleration(v: float, v0: float, gap: float | None, dv: float) -> float:
    """IDM: toward v0, behind a leader ``gap`` m ahead closing at ``dv`` m/s (None: free road)."""
    free = IDM["acc_max"] * (1.0 - (max(v, 0.0) / max(v0, 0.1)) ** IDM["delta"])
    if gap is None:
        return free
    s_star = IDM["distance"] + max(v, 0.0) * IDM["time"] + v * dv / (2 * math.sqrt(IDM["acc_max"] * IDM["comfort_dec"]))
    return free - IDM["acc_max"] * (max(s_star, 0.0) / max(gap, 0.1)) ** 2


def _lane_agents(scene: Scene, slot: int) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """(gap, speed) of the nearest vehicle ahead and behind in lane ``slot`` (bumper to bumper), or None."""
    from lanechange.planner.context import lateral_offsets

    now = scene.neighbor_history[0, :, -1].double()
    present = scene.neighbor_mask[0]
    off = lateral_offsets(now[None, :, :2], scene.lanes.double())[0, slot]
    width = float(scene.lane_width[0, slot])
    length = float(scene.ego_size[0, 0])
    ahead = behind = None
    for i in torch.nonzero(present & (off.abs() < width / 2)).flatten().tolist():
        x, v = float(now[i, 0]), float(torch.linalg.vector_norm(now[i, 3:5]))
        gap = abs(x) - (length + float(scene.neighbor_size[0, i, 0])) / 2
        if x > 0 and (ahead is None or gap < ahead[0]):
            ahead = (gap, v)
        if x <= 0 and (behind is None or gap < behind[0]):
            behind = (gap, v)
    return ahead, behind


def _pure_pursuit(scene: Scene, slot: int, v: float) -> float:
    """Steering toward the point of lane ``slot``'s centreline a look-ahead distance ahead."""
    pts = scene.lanes[0, slot, :, :2].double().numpy()
    look = max(6.0, 1.0 * v)
    dist = np.hypot(pts[:, 0], pts[:, 1])
    ahead = np.flatnonzero((pts[:, 0] > 0) & (dist >= look))
    target = pts[ahead[0]] if len(ahead) else pts[-1]
    alpha = math.atan2(target[1], target[0])
    return float(np.clip(math.atan(2 * WHEELBASE * math.sin(alpha) / max(float(np.hypot(*target)), 1e-3)), -MAX_STEER, MAX_STEER))


class IDMReplayPolicy:
    """The ``idm`` baseline on replayed traffic (see the module docstring). It does not change lanes
    while a red stop line lies ahead in its lane (the Scene does not say whether the other lanes'
    signals are red)."""

    name = "idm"

    def _acc(self, scene: Scene, slot: int, v: float) -> float:
        ahead, _ = _lane_agents(scene, slot)
        gap, dv = (ahead[0], v - ahead[1]) if ahead else (None, 0.0)
        if slot == 1 and bool(scene.stop_line_mask[0]) and bool(scene.signal_red[0]):
            stop_gap = float(scene.stop_line[0, 0]) - float(scene.ego_size[0, 0]) / 2
            if stop_gap > -1.0 and (gap is None or stop_gap < gap):
                gap, dv = max(stop_gap, 0.1), v
        return idm_acceleration(v, float(scene.lane_speed_limit[0, slot]), gap, dv)

    def __call__(self, scene: Scene) -> tuple[float, float, bool]:
        v = float(scene.ego_state[0, 3])
        acc_here = self._acc(scene, 1, v)
        best, best_gain = 1, MOBIL_GAIN
        for slot in (0, 2):
            if not bool(scene.lane_mask[0, slot]) or bool(scene.signal_red[0]):
                continue
            _, behind = _lane_agents(scene, slot)
            if behind is not None:
                follower_gap, follower_v = behind
                imposed = idm_acceleration(follower_v, float(scene.lane_speed_limit[0, slot]), follower_gap, follower_v - v)
                if follower_gap < 0 or imposed < -MOBIL_MAX_BRAKING:
                    continue
            gain = self._acc(scene, slot, v) - acc_here
            if gain > best_gain:
                best, best_gain = slot, gain
        slot = best
        a = self._acc(scene, slot, v)
        return a, _pure_pursuit(scene, slot, v), False


def planner_policy(agent) -> Policy:
    """A policy from an agent that plans on a Scene batch: the first control of its plan."""

    def act(scene: Scene) -> tuple[float, float, bool]:
        plan, _, _ = agent.plan(scene)
        controls = plan.controls[0, 0].double()
        failed = bool(getattr(plan, "failed", torch.zeros(1, dtype=torch.bool))[0]) or not bool(torch.isfinite(controls).all())
        if failed:
            return FALLBACK_DECEL, 0.0, True
        a, delta = controls.tolist()
        return a, delta, False

    return act


# ---------------------------------------------------------------------- episodes
@dataclass
class Step:
    a: float
    delta: float
    v: float
    limit: float
    headway: float | None
    lane: int
    side: tuple[int | None, int | None]


def _red_crossing(prep: Prepared, t: int, p0: np.ndarray, p1: np.ndarray) -> bool:
    """Whether the segment p0 -> p1 crosses a stop point whose signal demands a stop at step t."""
    if t >= len(prep.signals):
        return False
    m = prep.lanes
    for ls in prep.signals[t].lane_states:
        if ls.state not in STOP_STATES or int(ls.lane) not in m.index:
            continue
        stop = np.array([ls.stop_point.x, ls.stop_point.y])
        pts = m.points[m.index[int(ls.lane)]]
        k = int(np.argmin(np.hypot(*(pts - stop).T)))
        d = pts[min(k, len(pts) - 2) + 1] - pts[min(k, len(pts) - 2)]
        d = d / np.hypot(*d)
        n = np.array([-d[1], d[0]])
        before, after = float((p0 - stop) @ d), float((p1 - stop) @ d)
        if before < 0.0 <= after and abs(float((p1 - stop) @ n)) < RED_LIGHT_LATERAL:
            return True
    return False


def replay_options(config: dict[str, Any]) -> dict[str, Any]:
    """The log replay's settings from a scenario config (``--scenario-config`` of ``--scenario waymo``):
    ``off_route_m`` (m from the logged route that ends an episode, > 0; default :data:`OFF_ROUTE_M`) and
    ``max_steps`` (steps per episode at most, >= 1; default: to the scenario's end). Any other key, or a
    value out of range, raises ConfigError naming it."""
    from lanechange.errors import ConfigError

    unknown = sorted(set(config) - {"off_route_m", "max_steps"})
    if unknown:
        raise ConfigError(f"unknown scenario config key(s) {unknown} for waymo; valid keys: ['max_steps', 'off_route_m']")
    off_route = config.get("off_route_m", OFF_ROUTE_M)
    if isinstance(off_route, bool) or not isinstance(off_route, (int, float)) or not math.isfinite(off_route) or off_route <= 0:
        raise ConfigError(f"scenario config key 'off_route_m' must be a finite number > 0 (got {off_route!r})")
    max_steps = config.get("max_steps")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ConfigError(f"scenario config key 'max_steps' must be an integer >= 1 (got {max_steps!r})")
    return {"off_route_m": float(off_route), "max_steps": max_steps}


def replay_episode(scenario, policy: Policy, off_route_m: float = OFF_ROUTE_M, max_steps: int | None = None) -> dict[str, Any] | None:
    """One log-replay episode (at most ``max_steps`` steps); its metrics, or None when the SDC is not
    observed at the start."""
    prep = prepare(scenario)
    tr, sdc = prep.tracks, prep.sdc
    start, steps = HISTORY_STEPS - 1, tr.valid.shape[1]
    if steps <= start + 1 or not tr.valid[sdc, start]:
        return None
    xy, heading, vel, valid = tr.xy[sdc].copy(), tr.heading[sdc].copy(), tr.vel[sdc].copy(), tr.valid[sdc].copy()
    size = tr.size[sdc, start]
    state = np.array([*xy[start], heading[start], float(np.hypot(*vel[start]))])
    others = np.array([i for i in range(len(tr.valid)) if i != sdc], dtype=np.int64)
    s_start, _ = _route_arc(prep.route, xy[start])
    record: dict[str, Any] = {"collision": 0.0, "offroad": 0.0, "red_light_violation": 0.0, "solver_failures": 0}
    log: list[Step] = []
    lane_hint = None
    t = start
    last = steps - 1 if max_steps is None else min(steps - 1, start + max_steps)
    while t < last:
        past = slice(t - HISTORY_STEPS + 1, t + 1)
        at = scene_at(prep, t, EgoPast(xy[past], heading[past], vel[past], valid[past], size), lane_hint)
        if at is None:
            record["offroad"] = 1.0
            break
        lane_hint = at.lane
        scene = Scene.from_numpy({k: v[None] for k, v in as_float32(at.arrays).items()})
        a, delta, failed = policy(scene)
        record["solver_failures"] += int(failed)
        a, delta = float(np.clip(a, *ACC_RANGE)), float(np.clip(delta, -MAX_STEER, MAX_STEER))
        ahead, _ = _lane_agents(scene, 1)
        v = float(state[3])
        headway = step_safety_index([ahead[0]] if ahead else [], v)
        log.append(Step(a, delta, v, float(at.arrays["lane_speed_limit"][1]), headway, at.lane, at.side))
        nxt = step(torch.from_numpy(state)[None], torch.tensor([[a, delta]], dtype=torch.float64))[0].numpy()
        nxt[3] = max(nxt[3], 0.0)
        if _red_crossing(prep, t, state[:2], nxt[:2]):
            record["red_light_violation"] = 1.0
        t += 1
        state = nxt
        xy[t], heading[t], valid[t] = state[:2], state[2], True
        vel[t] = state[3] * np.array([math.cos(state[2]), math.sin(state[2])])
        present = others[tr.valid[others, t]]
        if boxes_overlap(state[:2], state[2], size, tr.xy[present, t], tr.heading[present, t], tr.size[present, t]).any():
            record["collision"] = 1.0
            break
        if _route_arc(prep.route, state[:2])[1] > off_route_m:
            record["offroad"] = 1.0
            break
    return _episode_record(record, log, prep, xy, start, t, s_start)


def _episode_record(record: dict, log: list[Step], prep: Prepared, xy: np.ndarray, start: int, end: int, s_start: float) -> dict:
    tr, sdc = prep.tracks, prep.sdc
    a = np.array([s.a for s in log]) if log else np.zeros(1)
    v = np.array([s.v for s in log]) if log else np.zeros(1)
    delta = np.array([s.delta for s in log]) if log else np.zeros(1)
    s_end, _ = _route_arc(prep.route, xy[end])
    logged_end = max(i for i in range(start, end + 1) if tr.valid[sdc, i]) if tr.valid[sdc, start : end + 1].any() else start
    logged_progress = _route_arc(prep.route, tr.xy[sdc, logged_end])[0] - s_start
    changes = sum(1 for prev, cur in zip(log, log[1:], strict=False) if cur.lane != prev.lane and cur.lane in prev.side)
    record.update(
        steps=len(log),
        progress_m=s_end - s_start,
        progress_ratio=(s_end - s_start) / logged_progress if logged_progress > 1.0 else float("nan"),
        speed_mps=float(v.mean()),
        acc_mps2=float(np.abs(a).mean()),
        lat_acc_mps2=float(np.abs(v**2 * np.tan(delta) / WHEELBASE).mean()),
        jerk_mps3=float(np.abs(np.diff(a) / DT).mean()) if len(a) > 1 else 0.0,
        speeding_rate=float(np.mean([s.v > s.limit + SPEEDING_MARGIN for s in log])) if log else 0.0,
        safety_index=safety_index(s.headway for s in log),
        lane_changes=changes,
        completed=float(not record["collision"] and not record["offroad"] and not record["solver_failures"]),
    )
    for h in LOG_ERR_S:
        i = start + int(round(h / DT))
        if i <= end and tr.valid[sdc, i]:
            record[f"log_err_{h:g}s"] = float(np.hypot(*(xy[i] - tr.xy[sdc, i])))
    if not math.isfinite(record["progress_ratio"]):
        del record["progress_ratio"]
    return record


# ---------------------------------------------------------------------- runs
EXTRA_REPORT_KEYS = {
    "offroad": "share of episodes leaving the logged route (or every lane)",
    "progress_ratio": "progress over the logged SDC's over the same steps",
    "jerk_mps3": "mean |jerk| (m/s^3)",
    "log_err_1s": "distance to the logged SDC 1 s after the start (m)",
    "log_err_3s": "3 s after (m)",
    "log_err_5s": "5 s after (m)",
}


def make_policies(agents: list[str], checkpoints: dict[str, str | None]) -> dict[str, Any]:
    """A policy per agent name: ``idm`` the replay baseline, any other an agent that plans on a Scene."""
    from lanechange.agent_options import build_agents
    from lanechange.errors import UsageError
    from lanechange.openloop import plans_on_scene_batch

    learned = [a for a in agents if a != "idm"]
    built = build_agents(learned, {a: checkpoints.get(a) for a in learned}) if learned else {}
    no_plan = [a for a, agent in built.items() if not plans_on_scene_batch(agent)]
    if no_plan:
        raise UsageError(
            f"--agents: log replay needs idm or agents that plan on a Scene (difflane and its variants, il); not: {', '.join(no_plan)}"
        )
    return {a: IDMReplayPolicy() if a == "idm" else planner_policy(built[a]) for a in agents}


def run_replay(
    paths: list, policies: dict[str, Any], episodes: int, out, argv: list[str] | None, command: str = "lanechange.waymo", **options
) -> dict[str, Any]:
    """Every agent's policy (:func:`make_policies`) on the first ``episodes`` scenarios of ``paths`` (in file order; scenarios whose SDC
    is not observed at the start are skipped); writes results.json and report.md as the testbed's
    closed-loop runs do (lanechange.report.write_results), with a table of the replay's own metrics.
    ``command`` is the module whose command line ``argv`` is (for the provenance)."""
    from lanechange.agent_options import agent_sources
    from lanechange.cli import progress_bar
    from lanechange.provenance import run_provenance
    from lanechange.report import SCHEMA_VERSION, format_cell, write_results
    from lanechange.waymo.reader import read_scenarios

    agents = list(policies)
    records: list[dict[str, Any]] = []
    skipped = n = 0
    with progress_bar(total=episodes, desc="episodes", unit="ep") as bar:
        for path in paths:
            for index, scenario in read_scenarios(path):
                if n >= episodes:
                    break
                results = {name: replay_episode(scenario, policy, **options) for name, policy in policies.items()}
                if any(r is None for r in results.values()):
                    skipped += 1
                    continue
                for name, r in results.items():
                    records.append({"agent": name, "seed": n, "family": "waymo", "scenario_id": scenario.scenario_id,
                                    "file": path.name, "record": index, **r})  # fmt: skip
                n += 1
                bar.update(1)
            if n >= episodes:
                break
    sources = {
        a: {"source": "built-in", "policy": "lanechange.waymo.replay.IDMReplayPolicy"} if a == "idm" else agent_sources([a])[a]
        for a in agents
    }
    meta = {
        "schema": SCHEMA_VERSION,
        "scenario": "waymo",
        "scenario_config": {"log_replay": True, **options},
        "seed": 0,
        "episodes": n,
        "episodes_requested": episodes,
        "scenarios_skipped": skipped,
        "waymo_files": [p.name for p in paths],
        "agents": agents,
        "agent_sources": sources,
        **run_provenance(command, argv),
    }
    doc = write_results(out, meta, records, agents)
    keys = [k for k in EXTRA_REPORT_KEYS if any(k in r["aggregate"] for r in doc["results"].values())]
    lines = ["", "## Log-replay metrics", "", "| agent | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in doc["results"].items():
        lines.append(f"| {name} | " + " | ".join(format_cell(r["aggregate"].get(k)) for k in keys) + " |")
    lines += ["", "Metrics: " + "; ".join(f"`{k}` {EXTRA_REPORT_KEYS[k]}" for k in keys) + "."]
    report = out / "report.md"
    report.write_text(report.read_text() + "\n".join(lines) + "\n")
    return doc
