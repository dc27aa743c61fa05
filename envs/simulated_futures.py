"""The neighbours' futures as the testbed itself will make them: a copy of the env run ahead.

:func:`simulated_futures` copies a LaneChangeEnv, drives the copy's ego with given actions and records
where the copies of the given vehicles go, in the ego frame of the original's current step (the
Scene's frame). It is a privileged predictor for experiments (``difflane-oracle-prediction``): it
knows every traffic driver's style, script and reaction to the ego's planned motion, which no
predictor reading a Scene can know.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np

from envs.scene_extraction import ego_frame, to_right_handed


def simulated_futures(env, vehicles: Sequence, ego_actions: Sequence[np.ndarray]) -> np.ndarray:
    """(N, T, 3) float64: (x, y, heading) in the current ego frame of each of ``vehicles`` (vehicles
    of ``env``'s road, e.g. a Scene's neighbours in slot order) after each of the T = len(ego_actions)
    policy steps of a copy of ``env`` whose ego takes those actions. ``env`` itself is left as it was.
    A vehicle the copy removes (recycled behind or ahead of its traffic window) continues at its last
    velocity from where it left."""
    base = env.unwrapped
    memo = {id(base.viewer): None} if getattr(base, "viewer", None) is not None else {}
    fork = copy.deepcopy(base, memo)
    index = {id(v): i for i, v in enumerate(base.road.vehicles)}
    tracked = [fork.road.vehicles[index[id(v)]] for v in vehicles]
    frame = ego_frame(base)
    dt = 1.0 / base.config["policy_frequency"]
    states = np.zeros((len(tracked), len(ego_actions), 5))
    for t, action in enumerate(ego_actions):
        fork.step(np.asarray(action, dtype=np.float32))
        on_road = {id(v) for v in fork.road.vehicles}
        for i, v in enumerate(tracked):
            if id(v) in on_road:
                states[i, t] = (v.position[0], v.position[1], v.heading, v.velocity[0], v.velocity[1])
            else:  # removed by the copy: constant velocity from its last state
                last = states[i, t - 1] if t > 0 else np.array((*v.position, v.heading, *v.velocity))
                states[i, t] = (last[0] + last[3] * dt, last[1] + last[4] * dt, *last[2:])
    return frame.states_to_ego(to_right_handed(states))[..., :3]
