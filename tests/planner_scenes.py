"""Random and canonical scenes for the planner tests (built with make_straight_scene)."""

from __future__ import annotations

import numpy as np
import torch

from lanechange.scene import Scene, make_straight_scene


def random_scene(rng: np.random.Generator) -> Scene:
    """A plausible straight-highway scene: random lanes, limits, ego speed and up to 8 neighbours,
    none overlapping the ego now."""
    lanes = (bool(rng.random() < 0.75), True, bool(rng.random() < 0.75))
    limits = tuple(float(v) for v in rng.uniform(18.0, 32.0, 3))
    ego_speed = float(rng.uniform(8.0, 30.0))
    neighbors = []
    for _ in range(int(rng.integers(0, 9))):
        slot = int(rng.choice([k for k in range(3) if lanes[k]]))
        y = 4.0 * (1 - slot) + float(rng.normal(0, 0.3))
        x = float(rng.uniform(-60.0, 90.0))
        if abs(x) < 10.0 and slot == 1 or abs(x) < 7.0:
            continue
        if any(abs(x - nx) < 8 and abs(y - ny) < 2 for nx, ny, _ in neighbors):
            continue
        neighbors.append((x, y, float(rng.uniform(8.0, 32.0))))
    return make_straight_scene(ego_speed, neighbors=neighbors, lanes_available=lanes, speed_limits=limits)


def random_batch(n: int, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    return Scene.stack([random_scene(rng) for _ in range(n)])


def random_b_init(scene: Scene, seed: int = 0, scale: float = 1.5) -> torch.Tensor:
    """Softmax of random logits over the available lanes, like a predictor's output: (B, 3)."""
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(scene.batch_size, 3, generator=g) * scale
    logits = logits.masked_fill(~scene.lane_mask, -1e9)
    return torch.softmax(logits, -1)
