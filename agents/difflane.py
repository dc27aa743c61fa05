"""difflane: the paper's agent. Scene -> predictor -> optimizer (inference mode) -> first control.

Two settings of the default agent are not the paper's (why, with the measurements:
docs/design-notes.md, section agents/difflane.py):
    starts="lanes"       one solve per available lane in one batch, from the predicted decision and
                         from every other lane's vertex; the lowest final cost wins
                         (:func:`lanechange.planner.solve_lane_starts`). The paper's Algorithm 1,
                         from the predicted decision alone, is ``starts="predicted"``.
    beta=1.0             the solver's step size, where the paper's is 0.5
                         (``SolverSettings.inference()``); the Levenberg-Marquardt damping and the
                         step's acceptance test keep each step from raising the cost.
Both are fields of :class:`DiffLaneSettings`, whose defaults are the registered ``difflane``.
``difflane-single-start`` is the paper's own setting (one start, beta 0.5), for comparison.
The DIPP baseline (DIPP's objective and model, one reference lane, no decision variables) and
difflane along that reference lane are the subclasses of agents.dipp.

Variants (the paper's ablations and baselines share this loop):
    decision_init=False  the optimizer starts from lane keeping instead of the predicted decision
    action_init=False    the optimizer starts from zero controls instead of the predicted ones
    fixed_weights=True   hand-set cost weights (the planner's defaults) instead of the learned ones
    cv_prediction=True   neighbours move at constant velocity instead of the predicted futures
    headway_s=0.5        not in the paper: the collision ellipse's longitudinal margin grows by this time
                         headway at the ego's current speed (the paper's margin is fixed)
    hold=True            not in the paper: in closed loop, while the lane change of the last executed
                         plan is under way (the ego still in the lane it left), the solve starts from
                         that lane's vertex instead of the predicted decision, so that a change is not
                         re-decided from the head's proposal at every step (docs/experiments.md)
    constraint_weights   {"binary": w_bi, "equality": w_eq} instead of the paper's (10, 1000), the
                         learned soft weights kept (the rows of the paper's Table V)
    constraints="augmented-lagrangian"  not in the paper (its future work): collision, red light and
                         road edge as hard constraints by augmented Lagrangian instead of soft
                         hinges (lanechange.planner.augmented_lagrangian; registered as ``difflane-al``,
                         with fallback="checked")
    fallback="penalty"   with constraints="augmented-lagrangian": a step whose constrained solve does not
                         converge (no plan met the constraints, or the rounds ran out) is solved again with
                         the penalty hinges and that plan is used (``penalty_fallback_rate``)
    fallback="checked"   as "penalty", but the penalty plan competes with the unconverged constrained plan
                         and two plans braking along the current lane (at the bound and at 3 m/s^2): the
                         penalty plan is used unless it is predicted to conflict within 1.5 s
                         (lanechange.plan_checks.first_conflict_step) and another conflicts later or not
                         at all, or the constrained plan's first conflict over the horizon comes later
                         than its own (lanechange.fallback_plans; ``braking_fallback_rate``)
    replan_every=N       not in the paper: a solve every N policy steps, its planned controls executed one
                         per step in between (1, the default: a solve at every step); a test of how much
                         the re-planning at 10 Hz hides prediction errors (docs/experiments.md)
    neighbor_headings="turn-bounded"  not in the paper: the neighbours' predicted headings turn at most
                         ``lanechange.headings.MAX_CURVATURE`` per metre of their predicted paths (the
                         predictor's own follow each step's direction, which for a slow vehicle can
                         point anywhere); read by the hard collision constraint and the plan checks
    stop_beaten_starts=True  not in the paper: a lane start stops once another has converged at a lower
                         cost than its current one (faster; it can change the winner: docs/performance.md)
    execute="track"      not in the paper: instead of the first planned control, pure pursuit of the
                         planned path 1.5 s ahead and the acceleration that reaches the planned speed
                         0.5 s ahead (registered as ``difflane-track``): it follows the plan's
                         shape where an unconverged solve's first control is poorly determined
                         (docs/design-notes.md).

The neighbours' predicted futures are anchored at their current state
(:func:`lanechange.scene.anchor_predictions`) before they reach the optimizer.

Devices: ``device`` (default the CPU) is where the predictor, the cost weights and the solver run;
each Scene is moved there before the predictor, and :meth:`DiffLaneAgent.plan` returns its tensors
on the device its Scene came on (the closed loop's action is always a numpy array for the env).

The solver's control bounds are the env's action ranges (set at ``reset(env)``,
:class:`lanechange.planner.ControlBounds`), so the executed first control is the planned one, never
clipped by the action's mapping; in closed loop the first planned steering also lies within the
steering-rate bound of the steering in effect (``ControlBounds.steering_now``); each solve records
whether its plan lies within the bounds (``plan_bound_violation_rate``). A solve that fails
(non-finite step) falls back to braking along the current lane; fallbacks are counted and never end
the episode.

Each solve records the decision head's own proposal (its argmax, before this variant's changes),
so the episode's metrics also count the steps by the decision proposed and by the one executed
(lanechange.metrics.DECISION_KEYS).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from agents.base import PlanInfo, normalize_continuous
from lanechange.batching import Asks, answer_each

if TYPE_CHECKING:
    from lanechange.data import Batch
    from lanechange.model import MostLikely
    from lanechange.planner import ControlBounds, PlanResult, SolverSettings
    from lanechange.planner.requests import SolveRequest
    from lanechange.scene import Scene

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "difflane-small.pt"
# the same model with its decision head retrained on the privileged teacher's lane labels
TEACHER_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("difflane-small-teacher.pt")
FALLBACK_DECEL = -3.0  # m/s^2
COMPLIANCE_TOL_BINARY = 0.05
COMPLIANCE_TOL_SUM = 0.01


EXECUTE_MODES = ("first-control", "track")
START_MODES = ("lanes", "predicted")
FALLBACK_MODES = ("none", "penalty", "checked")
NEIGHBOR_HEADING_MODES = ("predicted", "turn-bounded")
TRACK_LOOKAHEAD_S = 1.5  # pure pursuit of the planned path at this preview time...
TRACK_MIN_LOOKAHEAD_M = 10.0  # ...but at least this far ahead
TRACK_SPEED_S = 0.5  # acceleration: reach the planned speed at this preview time


def tracking_control(plan: torch.Tensor, speed: float, dt: float = 0.1) -> tuple[float, float]:
    """(acceleration, steering) that follow a planned trajectory (T, 4) in the ego frame: pure
    pursuit of the planned position ``TRACK_LOOKAHEAD_S`` ahead (at least ``TRACK_MIN_LOOKAHEAD_M``),
    and the acceleration that reaches the planned speed ``TRACK_SPEED_S`` ahead."""
    from lanechange.dynamics import WHEELBASE

    T = plan.shape[0]
    k_v = min(T, max(1, round(TRACK_SPEED_S / dt))) - 1
    acceleration = (float(plan[k_v, 3]) - speed) / ((k_v + 1) * dt)
    dist = torch.linalg.vector_norm(plan[:, :2], dim=-1)
    k = min(T - 1, max(0, round(TRACK_LOOKAHEAD_S / dt) - 1))
    while k < T - 1 and float(dist[k]) < TRACK_MIN_LOOKAHEAD_M:
        k += 1
    x, y = float(plan[k, 0]), float(plan[k, 1])
    d2 = max(x * x + y * y, 1e-6)
    steering = float(np.arctan(2.0 * WHEELBASE * y / d2))  # the circle through the ego and the point
    return acceleration, steering


@dataclass(frozen=True)
class DiffLaneSettings:
    """How the difflane agent plans in closed loop; the defaults are the registered ``difflane``."""

    beta: float | None = 1.0
    """The solver's step size; None: ``SolverSettings.inference().beta`` (the paper's 0.5)."""
    iterations: int | None = None
    """The solver's iteration cap; None: ``SolverSettings.inference().iterations`` (the paper's 10)."""
    starts: str = "lanes"
    """"lanes": one solve per available lane, the cheapest kept; "predicted": from the predicted decision only."""
    hold: bool = False
    """Closed loop: while the lane change of the last executed plan is under way, start from its
    lane's vertex instead of the predicted decision (:func:`held_lane_change`)."""
    execute: str = "first-control"
    """"first-control": the plan's first control; "track": pure pursuit of the planned path."""
    constraints: str = "penalty"
    """The solver's ``SolverSettings.constraints``: "penalty" (the paper's hinges) or "augmented-lagrangian"."""
    headway_s: float = 0.0
    """s: the collision ellipse's longitudinal margin grows by this headway at the ego's current speed
    (``PlannerGeometry.headway_s``; 0: the paper's fixed margin)."""
    replan_every: int = 1
    """Closed loop: solve every this many policy steps and execute the plan's controls in between
    (1: solve at every step). Only with execute="first-control"."""
    stop_beaten_starts: bool = False
    """starts="lanes": a lane start stops once another has converged at a lower cost
    (``SolverSettings.stop_beaten_starts``)."""
    fallback: str = "none"
    """constraints="augmented-lagrangian": "penalty" solves a plan whose constrained solve did not converge
    (its constraints not met within ``al_tol``, or its rounds run out) again with the penalty hinges and
    uses that plan; "checked" lets that plan compete with two plans braking along the current lane and uses
    the one whose first predicted conflict within 1.5 s comes latest (:func:`lanechange.fallback_plans.latest_conflict`);
    "none" keeps the constrained plan."""
    neighbor_headings: str = "predicted"
    """The neighbours' headings the planner and the plan checks read: "predicted" (the predictor's, the
    direction of each predicted step) or "turn-bounded" (along the same predicted paths, turning at most
    ``lanechange.headings.MAX_CURVATURE`` per metre travelled: :func:`lanechange.headings.turn_bounded_headings`)."""

    def solver(self, bounds: ControlBounds | None = None) -> SolverSettings:
        """The solver's settings: inference, with this agent's beta and iterations where given, and the
        control ``bounds`` (None: the planner's defaults, the env's default ranges)."""
        from lanechange.planner import SolverSettings

        changes = {k: v for k, v in (("beta", self.beta), ("iterations", self.iterations)) if v is not None}
        if bounds is not None:
            changes["bounds"] = bounds
        return SolverSettings.inference(**changes, constraints=self.constraints, stop_beaten_starts=self.stop_beaten_starts)

    def fallback_solver(self, bounds: ControlBounds | None = None) -> SolverSettings:
        """The settings of the fallback solve: :meth:`solver`'s with the penalty hinges."""
        return dataclasses.replace(self.solver(bounds), constraints="penalty")

    def record(self) -> dict:
        """These settings and the solver's they give, as a JSON-ready dict."""
        return {**dataclasses.asdict(self), "solver": self.solver().record()}


DEFAULT_SETTINGS = DiffLaneSettings()


def scene_on(scene: Scene, device: torch.device) -> Scene:
    """``scene`` on ``device``: itself where its tensors are there already, else a moved copy."""
    return scene if scene.ego_state.device == device else scene.to(device)


def plan_result_on(result: PlanResult, device: torch.device) -> PlanResult:
    """``result`` on ``device``: itself where its tensors are there already, else a moved copy."""
    if result.controls.device == device:
        return result
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    moved = {k: v.to(device) for k, v in fields.items() if isinstance(v, torch.Tensor)}
    return dataclasses.replace(result, **moved, cost_terms={k: v.to(device) for k, v in result.cost_terms.items()})


def compliant(decisions: torch.Tensor) -> torch.Tensor:
    """(B, T, 3) -> (B,) bool: every b within 0.05 of 0 or 1 and |sum b - 1| < 0.01 at every step."""
    near = torch.minimum(decisions.abs(), (1 - decisions).abs()) <= COMPLIANCE_TOL_BINARY
    sums = (decisions.sum(-1) - 1).abs() < COMPLIANCE_TOL_SUM
    return near.all(-1).all(-1) & sums.all(-1)


@dataclass(frozen=True)
class SolveRecord:
    """One closed-loop solve: the ego's lane index, the initial and the executed decision (-1, 0, +1),
    the solver's outcome (converged, decisions compliant, failed and fallen back to braking), the
    decision head's proposal (None for an agent whose lane is given, not decided: dipp), whether the
    planned controls lie within the solver's control bounds (lanechange.planner.within_bounds), the
    plan's own violations (lanechange.plan_checks: a predicted collision, a red-light crossing, a
    road-edge exit), and whether the plan is a fallback's (the penalty solve's, or braking along the lane)."""

    lane: int
    alpha_init: int
    alpha: int
    converged: bool
    compliant: bool
    failed: bool
    proposed: int | None = None
    plan_collision: bool = False
    plan_collision_from_behind: bool = False
    plan_red_light: bool = False
    plan_red_light_out_of_reach: bool = False
    plan_road_edge: bool = False
    within_bounds: bool = True
    penalty_fallback: bool = False
    braking_fallback: bool = False

    def plan_flags(self) -> list[str]:
        """The plan checks that flag this solve's plan, by name (empty: none)."""
        flags = {
            "overlap": self.plan_collision,
            "red line": self.plan_red_light and not self.plan_red_light_out_of_reach,
            "red line out of reach": self.plan_red_light_out_of_reach,
            "road edge": self.plan_road_edge,
            "bounds": not self.within_bounds,
        }
        return [name for name, flagged in flags.items() if flagged]

    def fallback_kind(self) -> str:
        """The fallback whose plan this solve executed: "penalty", "braking" or "none"."""
        return "braking" if self.braking_fallback else "penalty" if self.penalty_fallback else "none"


@dataclass
class StepPlan:
    """The plan at one closed-loop step: the solver's PlanResult (batch of one), the neighbours'
    predictions and the initial decision it started from, the decisions logged for it, and the
    decision head's proposal (None where the agent does not decide its lane)."""

    result: PlanResult
    predictions: torch.Tensor  # (1, N, T, 4)
    decision_init: torch.Tensor  # (1, 3)
    alpha_init: int
    alpha: int
    alpha_head: int | None = None


class DiffLaneAgent:
    name = "difflane"
    action_type = "continuous"
    decides_lane = True
    """Whether the optimizer decides the lane (else ``olc_rate`` is not defined and not recorded)."""
    recipe = "difflane-small"
    """The recipe (lanechange.recipes) named where a model file of another name is missing."""

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        decision_init: bool = True,
        action_init: bool = True,
        fixed_weights: bool = False,
        cv_prediction: bool = False,
        constraint_weights: dict[str, float] | None = None,
        iterations: int | None = DEFAULT_SETTINGS.iterations,
        beta: float | None = DEFAULT_SETTINGS.beta,
        execute: str = DEFAULT_SETTINGS.execute,
        starts: str = DEFAULT_SETTINGS.starts,
        constraints: str = DEFAULT_SETTINGS.constraints,
        hold: bool = DEFAULT_SETTINGS.hold,
        headway_s: float = DEFAULT_SETTINGS.headway_s,
        replan_every: int = DEFAULT_SETTINGS.replan_every,
        stop_beaten_starts: bool = DEFAULT_SETTINGS.stop_beaten_starts,
        fallback: str = DEFAULT_SETTINGS.fallback,
        neighbor_headings: str = DEFAULT_SETTINGS.neighbor_headings,
        name: str | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        from lanechange import recipes
        from lanechange.model.checkpoint import load_checkpoint, model_from_checkpoint
        from lanechange.planner import PlannerWeights

        if execute not in EXECUTE_MODES:
            raise ValueError(f"execute must be one of {EXECUTE_MODES}, got {execute!r}")
        if starts not in START_MODES:
            raise ValueError(f"starts must be one of {START_MODES}, got {starts!r}")
        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not path.exists():
            raise FileNotFoundError(f"no {self.name} checkpoint at {path}; {recipes.how_to_make(recipes.model_recipe(path, self.recipe))}")
        self.model_path = path
        self.model, self.weights = model_from_checkpoint(load_checkpoint(path), source=path)
        objective = self.weights.objective
        if fixed_weights:
            self.weights = PlannerWeights(learnable=False, objective=objective)
        if constraint_weights:
            learned = {k: float(v.detach()) for k, v in self.weights.values().items() if k in self.weights.soft_names}
            self.weights = PlannerWeights(soft=learned, hard=constraint_weights, learnable=False, objective=objective)
        if not (isinstance(headway_s, (int, float)) and 0.0 <= headway_s < float("inf")):
            raise ValueError(f"headway_s must be a finite number of seconds >= 0, got {headway_s!r}")
        if isinstance(replan_every, bool) or not isinstance(replan_every, int) or replan_every < 1:
            raise ValueError(f"replan_every must be a whole number of policy steps >= 1, got {replan_every!r}")
        if replan_every > 1 and execute != "first-control":
            raise ValueError(f"replan_every={replan_every} executes planned controls; it needs execute='first-control', got {execute!r}")
        if not isinstance(stop_beaten_starts, bool):
            raise ValueError(f"stop_beaten_starts must be true or false, got {stop_beaten_starts!r}")
        if fallback not in FALLBACK_MODES:
            raise ValueError(f"fallback must be one of {FALLBACK_MODES}, got {fallback!r}")
        if fallback != "none" and constraints != "augmented-lagrangian":
            raise ValueError(f"fallback={fallback!r} replaces unconverged constrained plans; it needs constraints='augmented-lagrangian'")
        if neighbor_headings not in NEIGHBOR_HEADING_MODES:
            raise ValueError(f"neighbor_headings must be one of {NEIGHBOR_HEADING_MODES}, got {neighbor_headings!r}")
        if headway_s:
            self.weights.geometry = dataclasses.replace(self.weights.geometry, headway_s=float(headway_s))
        self.device = torch.device(device)
        self.model.to(self.device)
        self.weights.to(self.device)
        self.decision_init, self.action_init, self.cv_prediction = decision_init, action_init, cv_prediction
        self.settings = DiffLaneSettings(
            beta=beta,
            iterations=iterations,
            starts=starts,
            execute=execute,
            constraints=constraints,
            hold=hold,
            headway_s=headway_s,
            replan_every=replan_every,
            stop_beaten_starts=stop_beaten_starts,
            fallback=fallback,
            neighbor_headings=neighbor_headings,
        )
        self.settings.solver().validated()  # an unknown constraints mode is refused here
        self.iterations, self.beta, self.execute, self.starts = iterations, beta, execute, starts
        if name:
            self.name = name
        self.plan_info: PlanInfo | None = None
        self.head_decision: torch.Tensor | None = None
        self.reset(None)

    def reset(self, env) -> None:
        """A new episode: the solver's control bounds become the env's action ranges (the planner's
        defaults where ``env`` has none, e.g. None)."""
        from lanechange.planner import ControlBounds

        self.plan_info = None
        self.solves: list[SolveRecord] = []
        self.held: int | None = None  # the lane change this step starts from (settings.hold), else None
        self.last_held: int | None = None  # the one the last act started from
        self.planned: list[tuple[float, float]] = []  # the last plan's controls not yet executed (settings.replan_every)
        config = getattr(getattr(env, "unwrapped", None), "config", None)
        ranged = isinstance(config, dict) and "acceleration_range" in config and "steering_range" in config
        self.env_bounds = ControlBounds.from_env_config(config) if ranged else ControlBounds()
        self.bounds = self.env_bounds

    def predict(self, scene):
        """The predictor's most likely future: (neighbour predictions, initial controls, initial
        decision), with this variant's changes (:meth:`from_most_likely`). Runs on the agent's
        device, and returns its tensors there."""
        return answer_each(self.predict_requests(scene))

    def predict_requests(self, scene) -> Asks[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """:meth:`predict`, yielding its prediction as a request (lanechange.model.prediction_requests)."""
        from lanechange.model.prediction_requests import PredictRequest

        scene = scene_on(scene, self.device)
        most_likely = yield PredictRequest(self.model, scene)
        return self.from_most_likely(scene, most_likely)

    @torch.inference_mode()
    def from_most_likely(self, scene, ml: MostLikely):
        """(neighbour predictions, initial controls, initial decision) from the predictor's most
        likely future ``ml`` on ``scene``, with this variant's changes (anchoring, constant
        velocity, turn-bounded headings, zeroed inits). Keeps the decision head's own proposal, (B,)
        in {-1, 0, 1} before those changes, in ``self.head_decision``."""
        from lanechange.headings import turn_bounded_headings
        from lanechange.planner import decision_from_b
        from lanechange.scene import anchor_predictions, constant_velocity_prediction

        preds, u0, d0 = ml.neighbor_futures, ml.ego_controls, ml.decision_probs
        self.head_decision = decision_from_b(ml.decision_probs)
        if self.cv_prediction:
            preds = constant_velocity_prediction(scene, steps=preds.shape[2])
        else:
            preds = anchor_predictions(scene, preds)
        if self.settings.neighbor_headings == "turn-bounded":
            now = scene.neighbor_history[:, :, -1]
            headings = turn_bounded_headings(preds[..., :2], now[..., :2], now[..., 2])
            preds = torch.cat((preds[..., :2], headings[..., None], preds[..., 3:]), -1)
        if not self.action_init:
            u0 = torch.zeros_like(u0)
        if not self.decision_init:
            d0 = torch.zeros_like(d0)
            d0[:, 1] = 1.0
        if self.held is not None:
            d0 = torch.nn.functional.one_hot(torch.full_like(self.head_decision, self.held + 1), 3).to(d0)
        return preds, u0, d0

    def solve_request(self, scene, preds, u0, d0, fallback: bool = False) -> SolveRequest:
        """The optimizer's solve in inference mode from this variant's starts, as a request (on the
        agent's device, where its inputs are moved): :meth:`optimize` solves it at once, an episode
        run beside others (lanechange.harness) with theirs. ``fallback``: with the fallback's settings."""
        from lanechange.planner.requests import SolveRequest

        scene = scene_on(scene, self.device)
        preds, u0, d0 = preds.to(self.device), u0.to(self.device), d0.to(self.device)
        settings = (self.settings.fallback_solver if fallback else self.settings.solver)(self.bounds)
        return SolveRequest(scene, preds, u0, d0, self.weights, settings, lane_starts=self.starts == "lanes")

    def optimize(self, scene, preds, u0, d0):
        """The optimizer in inference mode, from this variant's starts: a PlanResult, on the agent's
        device (where its inputs are moved)."""
        return self.solve_request(scene, preds, u0, d0).solve()

    def plan_requests(self, scene) -> Asks[tuple[PlanResult, torch.Tensor, torch.Tensor]]:
        """:meth:`plan`, yielding its prediction and its solve (lanechange.batching's requests), and the
        fallback's solve where ``settings.fallback`` asks for it (the rows replaced: ``self.fell_back``;
        of those, the rows whose plan brakes along the lane: ``self.braked``; with fallback="checked",
        per row ``self.candidate_conflicts``: each candidate's first conflicting planned step, 1-based,
        None where it has none, or None for a row that did not fall back)."""
        from lanechange.fallback_plans import braking_plan, latest_conflict
        from lanechange.planner.requests import plan_rows_where

        home = scene.ego_state.device
        on_device = scene_on(scene, self.device)
        preds, u0, d0 = yield from self.predict_requests(on_device)
        result = yield self.solve_request(on_device, preds, u0, d0)
        replaced = braked = torch.zeros_like(result.converged)
        self.candidate_conflicts = [None] * len(replaced)
        if self.settings.fallback != "none" and not bool(result.converged.all()):
            replaced = ~result.converged
            fallback = yield self.solve_request(on_device, preds, u0, d0, fallback=True)
            if self.settings.fallback == "checked":
                decels = (-self.bounds.acceleration[0], -FALLBACK_DECEL)
                candidates = [fallback, *(braking_plan(on_device, d, self.bounds, fallback) for d in decels), result]
                constrained = len(candidates) - 1  # the penalty plan and the constrained one are ranked over the horizon
                fallback, picked, steps = latest_conflict(on_device, preds, candidates, ranked=(0, constrained))
                replaced = replaced & (picked != constrained)
                braked = replaced & (picked > 0)
                names = ("penalty", *(f"braking {d:g}" for d in decels), "constrained")
                T = result.trajectory.shape[1]
                self.candidate_conflicts = [
                    {n: None if int(t) == T else int(t) + 1 for n, t in zip(names, row, strict=True)} if bool(r) else None
                    for row, r in zip(steps.T.tolist(), ~result.converged, strict=True)
                ]
            result = plan_rows_where(replaced, fallback, result)
        self.fell_back = replaced.to(home)  # the rows whose plan is the fallback's
        self.braked = braked.to(home)
        self.head_decision = self.head_decision.to(home)
        return plan_result_on(result, home), preds.to(home), d0.to(home)

    def plan(self, scene):
        """Predict and optimize for a Scene batch; returns (plan result, predictions, initial decision),
        and the decision head's proposal in ``self.head_decision``, on the device ``scene`` is on."""
        return answer_each(self.plan_requests(scene))

    def plan_step_requests(self, env, scene: Scene) -> Asks[StepPlan]:
        """:meth:`plan_step`, yielding its requests (its prediction and its solve)."""
        result, preds, d0 = yield from self.plan_requests(scene)
        head = int(self.head_decision[0])
        return StepPlan(result, preds, d0, alpha_init=int(d0[0].argmax()) - 1, alpha=int(result.alpha_star[0]), alpha_head=head)

    def plan_step(self, env, scene: Scene) -> StepPlan:
        """The closed-loop plan for the env's current step (``scene``: its Scene): the optimized
        decision is the one executed."""
        return answer_each(self.plan_step_requests(env, scene))

    def plan_batch(self, batch: Batch) -> PlanResult:
        """The plan (a PlanResult) for a data Batch, open loop."""
        return self.plan_batch_with_predictions(batch)[0]

    def plan_batch_with_predictions(self, batch: Batch) -> tuple[PlanResult, torch.Tensor]:
        """The plan for a data Batch, open loop, and the neighbours' predictions (B, N, T, 3) it read."""
        result, preds, _ = self.plan(batch.scene)
        return result, preds

    def act(self, env, obs) -> np.ndarray:
        return answer_each(self.act_requests(env, obs))

    def act_requests(self, env, obs) -> Asks[np.ndarray]:
        """:meth:`act`, yielding the requests it needs: its prediction and its solve (none while it
        executes a kept plan)."""
        if self.planned:  # settings.replan_every > 1: the last plan's next control
            a, delta = self.planned.pop(0)
            return normalize_continuous(env, a, -delta)
        return (yield from self.solve_and_act(env))

    def solve_and_act(self, env) -> Asks[np.ndarray]:
        """A prediction and a solve at the env's current step, yielded; returns its action (the plan's first control,
        or the fallback braking where it failed), and keeps the next ``replan_every - 1`` controls."""
        from envs.scene_extraction import scene_from_env
        from lanechange.plan_checks import overlap_details, plan_violations
        from lanechange.planner import within_bounds

        scene = scene_from_env(env)
        ego = env.unwrapped.vehicle
        # the steering in effect now bounds the first planned one (highway-env's steering turns right)
        self.bounds = self.env_bounds.at(-float(ego.action.get("steering", 0.0)))
        if self.settings.hold:
            self.held = held_lane_change(self.solves[-1] if self.solves else None, ego.lane_index[2], scene.lane_mask[0])
        self.last_held = self.held
        # a variant that plans otherwise never falls back
        self.fell_back = self.braked = torch.zeros(1, dtype=torch.bool, device=scene.ego_state.device)
        try:
            step = yield from self.plan_step_requests(env, scene)
        finally:
            bounds, self.bounds, self.held = self.bounds, self.env_bounds, None
        result, preds, d0, alpha = step.result, step.predictions, step.decision_init, step.alpha
        failed = bool(result.failed[0]) or not bool(torch.isfinite(result.controls).all())
        violations = plan_violations(scene, result.trajectory, preds, max_braking=-bounds.acceleration[0])
        self.solves.append(
            SolveRecord(
                lane=ego.lane_index[2],
                alpha_init=step.alpha_init,
                alpha=alpha,
                converged=bool(result.converged[0]),
                compliant=bool(compliant(result.decisions)[0]),
                failed=failed,
                proposed=step.alpha_head,
                plan_collision=bool(violations["collision"][0]),
                plan_collision_from_behind=bool(violations["collision_from_behind"][0]),
                plan_red_light=bool(violations["red_light"][0]),
                plan_red_light_out_of_reach=bool(violations["red_light_out_of_reach"][0]),
                plan_road_edge=bool(violations["road_edge"][0]),
                within_bounds=bool(within_bounds(result.controls, bounds)[0]),
                penalty_fallback=bool(self.fell_back[0] & ~self.braked[0]),
                braking_fallback=bool(self.braked[0]),
            )
        )
        valid = scene.neighbor_mask[0].numpy()
        self.plan_info = PlanInfo(
            plan=result.trajectory[0, :, :2].numpy(),
            predictions=preds[0, valid, :, :2].numpy(),
            decision_init=d0[0].numpy(),
            decision_final=result.decisions[0].mean(0).numpy(),
            alpha=alpha,
            solver={
                "iterations": int(result.iterations[0]),
                "converged": bool(result.converged[0]),
                "failed": failed,
                "cost": float(result.final_cost[0]),
                **({"starts": lane_start_outcomes(result)} if result.start_costs is not None else {}),
                **({"overlaps": overlap_details(scene, result.trajectory, preds)[0]} if violations["collision"][0] else {}),
                **({"candidates": self.candidate_conflicts[0]} if self.candidate_conflicts[0] is not None else {}),
            },
        )
        if failed:  # brake along the current lane
            steering = ego.steering_control(ego.lane_index)
            return normalize_continuous(env, FALLBACK_DECEL, steering)
        if self.execute == "track":
            a, delta = tracking_control(result.trajectory[0], float(scene.ego_state[0, 3]))
        else:
            controls = result.controls[0, : self.settings.replan_every].tolist()
            (a, delta), self.planned = controls[0], [tuple(c) for c in controls[1:]]  # within the env's ranges: not clipped
        # the planner steers in the ego frame (y left); highway-env's positive steering turns right
        return normalize_continuous(env, a, -delta)

    def episode_metrics(self) -> dict[str, float]:
        """Solver statistics of the episode, aggregated by the harness; where every solve recorded
        the decision head's proposal, also the decision keys (lanechange.metrics.DECISION_KEYS)."""
        from lanechange.metrics import decision_agreement

        solves = self.solves
        if not solves:
            return {}
        starts = lane_change_starts(solves)
        out = {
            "convergence_rate": float(np.mean([r.converged for r in solves])),
            "compliance_rate": float(np.mean([r.compliant for r in solves])),
            "solver_failures": float(sum(r.failed for r in solves)),
            "plan_collision_rate": float(np.mean([r.plan_collision for r in solves])),
            "plan_collision_from_behind_rate": float(np.mean([r.plan_collision_from_behind for r in solves])),
            "plan_collision_not_from_behind_rate": float(np.mean([r.plan_collision and not r.plan_collision_from_behind for r in solves])),
            "plan_red_light_rate": float(np.mean([r.plan_red_light for r in solves])),
            "plan_red_light_out_of_reach_rate": float(np.mean([r.plan_red_light_out_of_reach for r in solves])),
            "plan_road_edge_rate": float(np.mean([r.plan_road_edge for r in solves])),
            "plan_bound_violation_rate": float(np.mean([not r.within_bounds for r in solves])),
        }
        if self.settings.fallback != "none":
            out["penalty_fallback_rate"] = float(np.mean([r.penalty_fallback for r in solves]))
        if self.settings.fallback == "checked":
            out["braking_fallback_rate"] = float(np.mean([r.braking_fallback for r in solves]))
        if starts and self.decides_lane:
            out["olc_rate"] = sum(int(solves[s].alpha_init != solves[s].alpha) for s, _ in starts) / len(starts)
        if all(r.proposed is not None for r in solves):
            out.update(decision_agreement([r.proposed for r in solves], [r.alpha for r in solves]))
            out["lane_changes_started_left"] = float(sum(d == -1 for _, d in starts))
            out["lane_changes_started_right"] = float(sum(d == 1 for _, d in starts))
            if starts:
                out["lane_change_proposed_rate"] = sum(int(solves[s].proposed == d) for s, d in starts) / len(starts)
        return out


def lane_start_outcomes(result: PlanResult) -> dict[int, dict[str, float | int | None]]:
    """Each lane start of the first element of a :func:`lanechange.planner.solve_lane_starts` result,
    by its lane (-1 left, 0 keep, +1 right): its final cost (None where it failed) and the decision it
    ended with; lanes without a start are left out."""
    costs, alphas = result.start_costs[0].tolist(), result.start_alphas[0].tolist()
    return {
        k - 1: {"cost": costs[k] if math.isfinite(costs[k]) else None, "alpha": int(alphas[k])}
        for k in range(3)
        if not math.isnan(costs[k])
    }


def held_lane_change(last: SolveRecord | None, lane: int, lane_mask: torch.Tensor) -> int | None:
    """The lane change (-1 left, +1 right) a solve holds as its start: the one the ``last`` solve
    executed, while the ego is still in the lane it left (``lane``, its lane index now) and the target
    lane exists (``lane_mask`` (3,)); else None (the predicted decision starts)."""
    if last is None or last.alpha == 0 or last.lane != lane or not bool(lane_mask[last.alpha + 1]):
        return None
    return last.alpha


def lane_change_starts(solves: list[SolveRecord]) -> list[tuple[int, int]]:
    """(solve index, direction) of each lane change of an episode's solves: the lane index changes
    between two solves, and the change started at the first solve of the run just before it that
    asked for it (the same lane, the executed decision that direction)."""
    lanes = [r.lane for r in solves]
    out = []
    for t in range(1, len(solves)):
        if lanes[t] != lanes[t - 1]:
            direction = int(np.sign(lanes[t] - lanes[t - 1]))
            s = t - 1
            while s > 0 and solves[s - 1].alpha == direction and lanes[s - 1] == lanes[t - 1]:
                s -= 1
            out.append((s, direction))
    return out
