"""The open-loop scores of the neighbours' predictions against the ground truth and constant velocity."""

import math

import torch
from repo import ROOT

from agents.difflane import DiffLaneAgent
from agents.dipp import DIPPAgent
from agents.imitation import ILAgent
from lanechange import openloop
from lanechange.data import SceneDataset
from lanechange.prediction_quality import ERRORS, GROUPS, prediction_errors, prediction_report_lines, prediction_results
from lanechange.scene import constant_velocity_prediction, make_straight_scene

SHIPPED = ROOT / "models" / "difflane-small.pt"


def scene_with_futures(neighbors, truth_shift=None):
    """A straight-road scene whose neighbours' ground truth is constant velocity, shifted laterally
    by ``truth_shift[i]`` metres at every step for neighbour i."""
    scene = make_straight_scene(20.0, neighbors=neighbors)
    T = 50
    cv = constant_velocity_prediction(scene, steps=T)
    truth = torch.zeros(*cv.shape[:3], 5)
    truth[..., :3] = cv
    for i, dy in enumerate(truth_shift or ()):
        truth[0, i, :, 1] += dy
    mask = scene.neighbor_mask[..., None].expand(-1, -1, T).clone()
    ego = torch.zeros(1, T, 5)
    return scene.replace(
        ego_future=ego, ego_future_mask=torch.ones(1, T, dtype=torch.bool), neighbor_future=truth, neighbor_future_mask=mask
    )


def test_errors_are_the_mean_displacement_and_the_lane_group_is_the_planners_leaders_and_followers():
    # 0: leader in the ego's lane; 1: behind in the left lane; 2: behind in the ego's lane (no lane
    # vehicle: only adjacent lanes have one behind); 3: in the right lane, far ahead and faster (not in reach)
    nbs = [(25.0, 0.0, 15.0), (-12.0, 4.0, 24.0), (-10.0, 0.0, 20.0), (400.0, -4.0, 30.0)]
    scene = scene_with_futures(nbs, truth_shift=(1.0, 2.0, 3.0, 4.0))
    cv = constant_velocity_prediction(scene, steps=50)
    e = prediction_errors(cv, scene)
    assert math.isclose(float(e["cv_all_ade"]), (1 + 2 + 3 + 4) / 4, rel_tol=1e-6)
    assert math.isclose(float(e["cv_all_fde"]), 2.5, rel_tol=1e-6)
    assert math.isclose(float(e["cv_lane_ade"]), (1 + 2) / 2, rel_tol=1e-6)  # neighbours 0 and 1 only
    assert torch.equal(e["predicted_all_ade"], e["cv_all_ade"])
    better = cv.clone()
    better[0, :4, :, 1] += torch.tensor([1.0, 2.0, 3.0, 4.0])[:, None]  # exactly the ground truth
    e = prediction_errors(better, scene)
    assert float(e["predicted_all_ade"]) < 1e-5 and float(e["predicted_lane_fde"]) < 1e-5
    assert math.isclose(float(e["cv_lane_fde"]), 1.5, rel_tol=1e-6)


def test_x_bias_is_signed_negative_where_the_prediction_falls_behind():
    scene = scene_with_futures([(25.0, 0.0, 15.0), (-12.0, 4.0, 24.0)])
    cv = constant_velocity_prediction(scene, steps=50)
    slow = cv.clone()
    slow[0, 0, :, 0] -= torch.linspace(0.1, 5.0, 50)  # the leader predicted 5 m short at the last step
    slow[0, 1, :, 0] += 1.0  # the follower 1 m ahead at every step
    e = prediction_errors(slow, scene)
    assert math.isclose(float(e["predicted_lane_x_bias"]), (-5.0 + 1.0) / 2, rel_tol=1e-5)
    assert math.isclose(float(e["predicted_lane_fde"]), (5.0 + 1.0) / 2, rel_tol=1e-5)
    assert float(e["cv_lane_x_bias"]) == 0.0


def test_a_sample_without_lane_vehicles_has_no_lane_value_and_is_left_out():
    alone = scene_with_futures([(-10.0, 0.0, 20.0)], truth_shift=(1.0,))  # only a vehicle behind in the ego's lane
    e = prediction_errors(constant_velocity_prediction(alone, steps=50), alone)
    assert math.isnan(float(e["cv_lane_ade"])) and math.isclose(float(e["cv_all_ade"]), 1.0, rel_tol=1e-6)
    values = {k: [float(v)] for k, v in e.items()}
    out = prediction_results(values)
    assert out["lane_ade"] is None and out["all_ade"]["predicted"]["n"] == 1


def test_heading_error_is_the_footprints_turn_modulo_pi_and_the_slow_group_is_the_slow_neighbours():
    scene = scene_with_futures([(25.0, 0.0, 0.0), (-12.0, 4.0, 24.0), (40.0, -4.0, 1.5)])  # stopped, moving, slow
    cv = constant_velocity_prediction(scene, steps=50)
    turned = cv.clone()
    turned[0, 0, :, 2] += 0.3
    turned[0, 1, :, 2] += math.pi  # the same footprint
    turned[0, 2, :, 2] -= math.pi - 0.1  # turned by +0.1 modulo pi
    e = prediction_errors(turned, scene)
    assert float(e["cv_all_heading"]) == 0.0 and float(e["cv_slow_heading"]) == 0.0
    assert math.isclose(float(e["predicted_all_heading"]), (0.3 + 0.0 + 0.1) / 3, abs_tol=1e-5)
    assert math.isclose(float(e["predicted_slow_heading"]), (0.3 + 0.1) / 2, abs_tol=1e-5)  # the moving one is not slow
    assert float(e["predicted_all_ade"]) == 0.0  # a turn moves no centre
    fast = scene_with_futures([(25.0, 0.0, 20.0)])
    assert math.isnan(float(prediction_errors(constant_velocity_prediction(fast, steps=50), fast)["cv_slow_heading"]))


def test_paired_difference_is_predicted_minus_constant_velocity_over_the_same_samples():
    per_sample = {f"{s}_{g}_{m}": [] for s in ("predicted", "cv") for g in GROUPS for m in ERRORS}
    for k in per_sample:
        per_sample[k] = [1.0, 2.0, 3.0, float("nan")] if k.startswith("predicted") else [2.0, 2.5, 4.0, 1.0]
    out = prediction_results(per_sample)["all_ade"]
    assert out["predicted"]["n"] == 3 and math.isclose(out["cv"]["mean"], 8.5 / 3)
    d = out["difference"]
    assert math.isclose(d["diff"], -2.5 / 3) and d["n"] == 3 and d["ci95"][1] < 0 and d["real"]


def test_open_loop_scores_the_predictions_each_agent_hands_its_planner(tiny_dataset):
    data = SceneDataset(tiny_dataset / "val", verify_hash=False)
    built = {
        "difflane": DiffLaneAgent(SHIPPED),
        "cv": DiffLaneAgent(SHIPPED, cv_prediction=True),
        "il": ILAgent(ROOT / "models" / "il-small.pt"),
        "dipp": DIPPAgent(),
    }
    results = openloop.open_loop(built, data, batch_size=6, max_batches=1)
    batch = next(data.batches(6))
    preds, _, _ = DiffLaneAgent(SHIPPED).predict(batch.scene)
    direct = prediction_errors(preds, batch.scene)
    mine = results["difflane"]["prediction"]["all_ade"]
    finite = direct["predicted_all_ade"][torch.isfinite(direct["predicted_all_ade"])]
    assert math.isclose(mine["predicted"]["mean"], float(finite.mean()), rel_tol=1e-6)
    assert mine["difference"]["diff"] != 0.0
    _, dipp_preds, _ = DIPPAgent().plan_on_lane(batch.scene, batch.expert_alpha)  # what its planner read
    dipp = prediction_errors(dipp_preds, batch.scene)["predicted_all_ade"]
    dipp_mean = results["dipp"]["prediction"]["all_ade"]["predicted"]["mean"]
    assert math.isclose(dipp_mean, float(dipp[torch.isfinite(dipp)].mean()), rel_tol=1e-6)
    cv = results["cv"]["prediction"]
    assert all(v is None or v["difference"]["diff"] == 0.0 for v in cv.values())  # its predictions are constant velocity
    assert "prediction" not in results["il"]  # no predictions reach a planner
    assert results["difflane"]["decision"]["predicted"]["expert_alpha"]["n"] == 6  # the decision scores are kept
    lines = prediction_report_lines(results)
    assert "## Predictions against constant velocity" in lines
    assert sum(line.startswith("| difflane |") for line in lines) == len(GROUPS) and not any(line.startswith("| il |") for line in lines)


def test_agents_with_the_same_futures_share_their_rows_of_the_report():
    def entry(offset):
        values = {}
        for group in GROUPS:
            for error in ERRORS:
                values[f"predicted_{group}_{error}"] = [1.0 + offset, 2.0 + offset, 1.5 + offset]
                values[f"cv_{group}_{error}"] = [1.2, 2.1, 1.4]
        return {"prediction": prediction_results(values)}

    results = {"difflane": entry(0.0), "difflane-fixed-weights": entry(0.0), "dipp": entry(0.5), "il": {}}
    rows = [line for line in prediction_report_lines(results) if line.startswith("| ") and "---" not in line][1:]
    assert [row.split(" | ")[0] for row in rows] == ["| difflane, difflane-fixed-weights"] * len(GROUPS) + ["| dipp"] * len(GROUPS)
