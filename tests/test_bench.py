"""The planner benchmark's profile: it accounts for the solve and leaves the solver as it was."""

from __future__ import annotations

import torch

import lanechange.planner.objective as objective
import lanechange.planner.solver as solver
from lanechange.bench.planner import PROFILE_STAGES, _scene, profile_inference
from lanechange.planner import PlannerWeights, solve
from lanechange.scene import constant_velocity_prediction


def test_profile_breaks_the_solve_down_and_restores_the_solver():
    originals = {name: getattr(solver, name) for module, name, _ in PROFILE_STAGES if module.endswith("solver")}
    J = objective.StepTerms.J
    scene = _scene(0)
    pred = constant_velocity_prediction(scene)

    def once():
        return solve(scene, pred, torch.zeros(1, 50, 2), torch.tensor([[0.3, 0.5, 0.2]]), PlannerWeights(), iterations=3)

    out = profile_inference(once, repeats=2)
    stages = out["stages_ms"]
    # every stage ran, and the stages (with the rest) add up to the profiled solve
    assert all(v > 0 for k, v in stages.items() if k != "iteration bookkeeping (the rest)")
    assert abs(sum(stages.values()) - out["profiled_solve_ms"]) < 0.01
    assert out["torch_calls_per_solve"] > 100
    assert all(getattr(solver, name) is fn for name, fn in originals.items())
    assert objective.StepTerms.J is J
