"""Training losses and validation metrics of the predictor (paper Sec. III-A, Eq. 24).

Every function is NaN-free for scenes with no neighbours, masked lanes or masked future steps,
and raises a ValueError when the scene carries no futures.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from lanechange.model.predictor import MostLikely, PredictorOutput
from lanechange.scene import Scene

MIN_PROB = 1e-8


def _require_futures(scene: Scene, what: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    if scene.ego_future is None or scene.ego_future_mask is None or scene.neighbor_future is None or scene.neighbor_future_mask is None:
        raise ValueError(f"{what} needs ground-truth futures, but the scene has none (ego_future / neighbor_future are unset)")
    return scene.ego_future, scene.ego_future_mask, scene.neighbor_future, scene.neighbor_future_mask


def _check_horizon(output: PredictorOutput, ego_future: torch.Tensor) -> None:
    t_pred, t_gt = output.ego_futures.shape[2], ego_future.shape[1]
    if t_pred != t_gt:
        raise ValueError(f"the predictor's horizon T={t_pred} differs from the scene's futures T={t_gt}")


def _masks(output: PredictorOutput, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """Float masks: ego (B, T) and neighbours (B, N, T) (valid future step of a present neighbour)."""
    _, ego_mask, _, nb_mask = _require_futures(scene, "the loss")
    dtype = output.ego_futures.dtype
    return ego_mask.to(dtype), (nb_mask & output.neighbor_mask.unsqueeze(-1)).to(dtype)


def displacement_errors(output: PredictorOutput, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """Euclidean position errors of every future: ego (B, K, T) and neighbours (B, K, N, T)."""
    ego_future, _, nb_future, _ = _require_futures(scene, "displacement_errors")
    _check_horizon(output, ego_future)
    ego_err = torch.linalg.vector_norm(output.ego_futures[..., :2] - ego_future[:, None, :, :2], dim=-1)
    nb_err = torch.linalg.vector_norm(output.neighbor_futures[..., :2] - nb_future[:, None, ..., :2], dim=-1)
    return ego_err, nb_err


class BestFuture(NamedTuple):
    """The future closest to the ground truth, with what the losses read of it."""

    best_k: torch.Tensor  # (B,) long: the future with the least summed displacement error
    batch: torch.Tensor  # (B,) arange, to index the futures with best_k
    ego_future: torch.Tensor  # (B, T, 5) the ground truth
    nb_future: torch.Tensor  # (B, N, T, 5)
    ego_mask: torch.Tensor  # (B, T) float
    nb_mask: torch.Tensor  # (B, N, T) float


def best_future(output: PredictorOutput, scene: Scene, what: str) -> BestFuture:
    """The future k̂ that minimises the summed displacement error over the ego and all valid
    neighbour steps (``what`` names the caller in the missing-futures error)."""
    ego_future, _, nb_future, _ = _require_futures(scene, what)
    _check_horizon(output, ego_future)
    ego_mask, nb_mask = _masks(output, scene)
    ego_err, nb_err = displacement_errors(output, scene)
    total = (ego_err * ego_mask[:, None]).sum(-1) + (nb_err * nb_mask[:, None]).sum((-2, -1))  # (B, K)
    best_k = total.detach().argmin(dim=-1)
    return BestFuture(best_k, torch.arange(best_k.shape[0], device=best_k.device), ego_future, nb_future, ego_mask, nb_mask)


def prediction_loss(output: PredictorOutput, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """Winner-takes-all prediction loss. Returns (loss, best_k (B,) long).

    The best future k̂ (:func:`best_future`); the loss is the smooth L1 of that future's positions
    (ego from its rolled-out trajectory), a masked mean for the ego plus a masked mean for the neighbours.
    """
    f = best_future(output, scene, "prediction_loss")
    ego_pred = output.ego_futures[f.batch, f.best_k, :, :2]
    nb_pred = output.neighbor_futures[f.batch, f.best_k, ..., :2]
    ego_l1 = F.smooth_l1_loss(ego_pred, f.ego_future[..., :2], reduction="none").sum(-1)
    nb_l1 = F.smooth_l1_loss(nb_pred, f.nb_future[..., :2], reduction="none").sum(-1)
    ego_loss = (ego_l1 * f.ego_mask).sum() / f.ego_mask.sum().clamp(min=1.0)
    nb_loss = (nb_l1 * f.nb_mask).sum() / f.nb_mask.sum().clamp(min=1.0)
    return ego_loss + nb_loss, f.best_k


def multi_agent_loss(output: PredictorOutput, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """DIPP's prediction loss (its ``MFMA_loss`` less the score term). Returns (loss, best_k (B,) long).

    The best future k̂ (:func:`best_future`); then, for the ego and each neighbour slot, the
    smooth L1 of that future's (x, y, heading) to the ground truth averaged over the batch and the
    steps, plus the same at the last step, summed over the slots. Steps without ground truth are 0
    on both sides (they count in the averages, as in DIPP).
    """
    f = best_future(output, scene, "multi_agent_loss")
    pred = torch.cat((output.ego_futures[f.batch, f.best_k, None, :, :3], output.neighbor_futures[f.batch, f.best_k, ..., :3]), 1)
    truth = torch.cat((f.ego_future[:, None, :, :3], f.nb_future[..., :3]), 1)  # (B, 1 + N, T, 3)
    mask = torch.cat((f.ego_mask[:, None], f.nb_mask), 1)[..., None]
    pred, truth = pred * mask, truth * mask
    per_step = F.smooth_l1_loss(pred, truth, reduction="none").mean((0, 2, 3))  # (1 + N,)
    last = F.smooth_l1_loss(pred[:, :, -1], truth[:, :, -1], reduction="none").mean((0, 2))
    return (per_step + last).sum(), f.best_k


def score_loss(output: PredictorOutput, best_k: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the score logits (B, K) to the best future's index."""
    return F.cross_entropy(output.score_logits, best_k)


def decision_loss(
    decision: PredictorOutput | MostLikely | torch.Tensor,
    target_alpha: torch.Tensor,
    *,
    from_logits: bool = True,
    lane_mask: torch.Tensor | None = None,
    class_weights: torch.Tensor | None = None,
    focal_gamma: float = 0.0,
) -> torch.Tensor:
    """Cross-entropy of decisions to a target lane alpha in {-1, 0, +1} (class alpha + 1).

    ``decision``: a PredictorOutput (its logits, (B, K, 3)), a MostLikely (logits, (B, 3)) or a
    tensor of logits (``from_logits``) or probabilities (..., 3). ``target_alpha`` has the leading
    shape of ``decision`` or just (B,), then it applies to every future. Log-probabilities are
    floored at log(1e-8), so a target on a masked lane costs ~18.4, never inf; pass
    ``lane_mask`` (B, 3) to reject such targets instead.

    ``class_weights`` (3,) weights each target class (alpha -1, 0, +1): the loss is then the
    weighted mean, sum_i w[y_i] l_i / sum_i w[y_i] (e.g. :func:`inverse_frequency_weights`).
    ``focal_gamma`` > 0 is the focal loss, each term scaled by (1 - p_y)^gamma. With neither, the
    plain mean cross-entropy.
    """
    if isinstance(decision, (PredictorOutput, MostLikely)):
        decision, from_logits = decision.decision_logits, True
    if decision.shape[-1] != 3:
        raise ValueError(f"decision_loss: the decision must end in 3 lane slots, got shape {tuple(decision.shape)}")
    target_alpha = torch.as_tensor(target_alpha, device=decision.device)
    if target_alpha.is_floating_point():
        if not torch.equal(target_alpha, target_alpha.round()):
            raise ValueError("decision_loss: target_alpha must hold integers in {-1, 0, 1}")
        target_alpha = target_alpha.round()
    target = target_alpha.long() + 1
    if ((target < 0) | (target > 2)).any():
        raise ValueError(f"decision_loss: target_alpha must be in {{-1, 0, 1}}, got values {sorted(set((target - 1).tolist()))}")
    lead = decision.shape[:-1]
    if target.shape != lead:
        if target.dim() == 1 and target.shape[0] == lead[0]:
            target = target.view(-1, *([1] * (len(lead) - 1))).expand(lead)
        else:
            raise ValueError(f"decision_loss: target_alpha of shape {tuple(target.shape)} does not match decisions {tuple(decision.shape)}")
    if lane_mask is not None:
        ok = torch.gather(lane_mask.view(lane_mask.shape[0], *([1] * (len(lead) - 1)), 3).expand(*lead, 3), -1, target.unsqueeze(-1))
        if not ok.all():
            raise ValueError("decision_loss: a target lane is unavailable (lane_mask is False there)")
    if from_logits:
        log_p = torch.log_softmax(decision, dim=-1)
    else:
        log_p = torch.log(decision.clamp(min=MIN_PROB))
    log_p = log_p.clamp(min=torch.log(torch.tensor(MIN_PROB)).item())
    if class_weights is None and focal_gamma == 0:
        return F.nll_loss(log_p.reshape(-1, 3), target.reshape(-1))
    picked = torch.gather(log_p.reshape(-1, 3), -1, target.reshape(-1, 1)).squeeze(-1)
    terms = -picked
    if focal_gamma:
        terms = terms * (1 - picked.exp()).clamp(min=0.0) ** focal_gamma
    if class_weights is None:
        return terms.mean()
    w = torch.as_tensor(class_weights, dtype=terms.dtype, device=terms.device)[target.reshape(-1)]
    return (w * terms).sum() / w.sum().clamp(min=MIN_PROB)


def inverse_frequency_weights(alpha: torch.Tensor | list[int]) -> torch.Tensor:
    """(3,) class weights for alpha in {-1, 0, +1}: n / (k * n_c) for a class with n_c > 0 of the n
    samples, k the number of classes that occur (so the weights of the samples add up to n, and a
    balanced set weighs 1 each); 0 for a class that does not occur."""
    a = torch.as_tensor(alpha).long().reshape(-1) + 1
    if ((a < 0) | (a > 2)).any() or a.numel() == 0:
        raise ValueError("inverse_frequency_weights needs at least one decision, each in {-1, 0, 1}")
    counts = torch.bincount(a, minlength=3).double()
    present = int((counts > 0).sum())
    return torch.where(counts > 0, a.numel() / (present * counts.clamp(min=1)), torch.zeros_like(counts))


def agent_ade(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each agent's mean displacement error over its valid steps: ``err`` and ``mask`` (..., T) ->
    (...,); 0 for an agent with none."""
    return (err * mask).sum(-1) / mask.sum(-1).clamp(min=1.0)


def agent_fde(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each agent's ``err`` (a displacement, or any per-step error) at its last valid step: (..., T)
    -> (...,); the first step's for an agent with none."""
    steps = torch.arange(mask.shape[-1], device=mask.device).expand_as(mask)
    last = torch.where(mask > 0, steps, torch.zeros_like(steps)).amax(dim=-1, keepdim=True)
    return torch.gather(err, -1, last).squeeze(-1)


@torch.no_grad()
def ade_fde(output: PredictorOutput, scene: Scene) -> dict[str, float]:
    """Validation metrics of the most likely future, plus the ego's minimum ADE over the K futures.

    Returns ``ego_ade``, ``ego_fde``, ``neighbor_ade``, ``neighbor_fde``, ``min_ego_ade`` (metres)
    and the counts they average over (``ego_count`` scenes, ``neighbor_count`` neighbours), so
    callers can weight batches; a metric with nothing to average is 0.0. FDE uses each agent's
    last valid future step.
    """
    ego_mask, nb_mask = _masks(output, scene)
    ego_err, nb_err = displacement_errors(output, scene)
    batch = torch.arange(ego_err.shape[0], device=ego_err.device)
    best = output.scores.argmax(dim=-1)

    ego_has = ego_mask.sum(-1) > 0  # (B,)
    nb_has = nb_mask.sum(-1) > 0  # (B, N)
    e_err, n_err = ego_err[batch, best], nb_err[batch, best]

    def mean(values: torch.Tensor, valid: torch.Tensor) -> float:
        return float((values * valid).sum() / valid.sum().clamp(min=1))

    min_ade = agent_ade(ego_err, ego_mask[:, None]).amin(dim=-1)
    return {
        "ego_ade": mean(agent_ade(e_err, ego_mask), ego_has),
        "ego_fde": mean(agent_fde(e_err, ego_mask), ego_has),
        "neighbor_ade": mean(agent_ade(n_err, nb_mask), nb_has),
        "neighbor_fde": mean(agent_fde(n_err, nb_mask), nb_has),
        "min_ego_ade": mean(min_ade, ego_has),
        "ego_count": float(ego_has.sum()),
        "neighbor_count": float(nb_has.sum()),
    }
