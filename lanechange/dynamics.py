"""The kinematic bicycle model of the paper's Eq. (2): the project's single implementation.

State x = (p_x, p_y, theta, v); control u = (a, delta). Batched, differentiable, any float dtype.

The paper's model advances heading by ``v / L * tan(delta) * dt``. highway-env integrates a
centre-of-gravity bicycle (slip angle ``beta = atan(tan(delta) / 2)``, heading rate
``v sin(beta) / (L / 2)``), which agrees to first order in delta when ``L`` is the vehicle length
(5 m): that is why ``WHEELBASE`` defaults to 5 m. The planner, the imitation-learning decoders and
the metrics all call :func:`rollout`; :func:`controls_from_states` is its inverse, used to recover
expert controls from recorded trajectories.
"""

from __future__ import annotations

import torch

DT = 0.1
WHEELBASE = 5.0
STATE_DIM = 4
CONTROL_DIM = 2


def step(state: torch.Tensor, control: torch.Tensor, dt: float = DT, wheelbase: float = WHEELBASE) -> torch.Tensor:
    """One step of Eq. (2). ``state`` (..., 4), ``control`` (..., 2) -> next state (..., 4)."""
    px, py, theta, v = state.unbind(-1)
    a, delta = control.unbind(-1)
    return torch.stack(
        (
            px + v * torch.cos(theta) * dt,
            py + v * torch.sin(theta) * dt,
            theta + v / wheelbase * torch.tan(delta) * dt,
            v + a * dt,
        ),
        dim=-1,
    )


def rollout(x0: torch.Tensor, controls: torch.Tensor, dt: float = DT, wheelbase: float = WHEELBASE) -> torch.Tensor:
    """Roll Eq. (2) forward from ``x0`` (B, 4) under ``controls`` (B, T, 2).

    Returns the states x(1..T) as (B, T, 4); state ``t`` results from controls ``0..t``.
    Written in closed form (cumulative sums) rather than a Python loop: heading and speed are
    cumulative sums of the controls, positions are cumulative sums of the resulting velocities.
    """
    if x0.shape[-1] != STATE_DIM or controls.shape[-1] != CONTROL_DIM:
        raise ValueError(f"rollout expects x0 (B, 4) and controls (B, T, 2), got {tuple(x0.shape)} and {tuple(controls.shape)}")
    a, delta = controls.unbind(-1)
    px0, py0, th0, v0 = (x0[..., i : i + 1] for i in range(4))
    # speed before each step: v(0..T-1); speed after: v(1..T)
    v_after = v0 + torch.cumsum(a * dt, dim=-1)
    v_before = torch.cat((v0, v_after[..., :-1]), dim=-1)
    th_after = th0 + torch.cumsum(v_before / wheelbase * torch.tan(delta) * dt, dim=-1)
    th_before = torch.cat((th0, th_after[..., :-1]), dim=-1)
    px = px0 + torch.cumsum(v_before * torch.cos(th_before) * dt, dim=-1)
    py = py0 + torch.cumsum(v_before * torch.sin(th_before) * dt, dim=-1)
    return torch.stack((px, py, th_after, v_after), dim=-1)


def controls_from_states(states: torch.Tensor, dt: float = DT, wheelbase: float = WHEELBASE, max_steer: float = 0.6) -> torch.Tensor:
    """Invert Eq. (2): the controls that take ``states[:, t]`` to ``states[:, t+1]``.

    ``states`` (B, T+1, 4) including the current state first -> controls (B, T, 2).
    Steering is undefined at standstill; there it is set to 0. ``max_steer`` clamps the result.
    """
    v = states[..., :-1, 3]
    a = (states[..., 1:, 3] - v) / dt
    dtheta = torch.atan2(torch.sin(states[..., 1:, 2] - states[..., :-1, 2]), torch.cos(states[..., 1:, 2] - states[..., :-1, 2]))
    moving = v.abs() > 0.1
    safe_v = torch.where(moving, v, torch.ones_like(v))
    delta = torch.where(moving, torch.atan(dtheta * wheelbase / (safe_v * dt)), torch.zeros_like(v))
    return torch.stack((a, delta.clamp(-max_steer, max_steer)), dim=-1)
