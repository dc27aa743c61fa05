"""difflane with the neighbours' true futures in place of the predictor's (not in the paper).

``difflane-oracle-prediction`` is an upper bound for what prediction can give the planner, for the
question whether prediction matters in a traffic (docs/experiments.md). In closed loop its planner
reads :func:`envs.simulated_futures.simulated_futures`: a copy of the env run 5 s ahead, its ego
executing the rest of the last plan (holding the plan's last control at its end; at an episode's
first step, no acceleration and no steering), so the futures include the traffic's reactions to that
motion, every driver's style and every scripted event (a cut-in, a hard brake). Open loop, on data,
it reads the recorded futures (constant velocity where a neighbour's is masked). The initial controls
and decision are still the model's; everything else is difflane's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from agents.base import normalize_continuous
from agents.difflane import DiffLaneAgent, StepPlan

if TYPE_CHECKING:
    from lanechange.batching import Asks


class OracleFuturesAgent(DiffLaneAgent):
    """:class:`DiffLaneAgent` whose planner reads the neighbours' true futures (the module docstring)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("name", "difflane-oracle-prediction")
        super().__init__(*args, **kwargs)

    def reset(self, env) -> None:
        super().reset(env)
        self.futures: torch.Tensor | None = None  # (1, N, T, 3): what predict hands the planner this step
        self.last_controls: list[tuple[float, float]] = []  # the last plan's controls (a, delta)

    def plan_step_requests(self, env, scene) -> Asks[StepPlan]:
        from envs.scene_extraction import neighbor_vehicles
        from envs.simulated_futures import simulated_futures

        vehicles = neighbor_vehicles(env, scene.neighbor_history.shape[1])
        steps = self.model.config.T
        rest = self.last_controls[self.settings.replan_every :] or [(0.0, 0.0)]  # what is left of the last plan
        controls = (rest + [rest[-1]] * steps)[:steps]
        actions = [normalize_continuous(env, a, -delta) for a, delta in controls]  # the env steers right-positive
        futures = torch.zeros(1, scene.neighbor_history.shape[1], steps, 3, dtype=scene.ego_history.dtype)
        if vehicles:
            futures[0, : len(vehicles)] = torch.as_tensor(simulated_futures(env, vehicles, actions), dtype=futures.dtype)
        self.futures = futures
        try:
            step = yield from super().plan_step_requests(env, scene)
        finally:
            self.futures = None
        self.last_controls = [tuple(c) for c in step.result.controls[0].tolist()]
        return step

    @torch.inference_mode()
    def from_most_likely(self, scene, ml):
        from lanechange.scene import constant_velocity_prediction

        preds, u0, d0 = super().from_most_likely(scene, ml)
        if self.futures is not None:
            preds = self.futures.to(preds)
        elif scene.has_future:  # open loop: the recorded futures
            steps = preds.shape[2]
            true = scene.neighbor_future[:, :, :steps, :3].to(preds)
            valid = scene.neighbor_future_mask[:, :, :steps, None]
            preds = torch.where(valid, true, constant_velocity_prediction(scene, steps=steps).to(preds))
        return preds, u0, d0
