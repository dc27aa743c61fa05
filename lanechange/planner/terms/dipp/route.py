"""DIPP's route tracking at the odd steps (DIPP's ``1::2``): ``sqrt(w_xy) d n_x``, ``sqrt(w_xy) d n_y``
(the position's offset d to the route's centreline along its unit normal n: DIPP's error to the
nearest point of its reference line) and ``sqrt(w_theta) (theta - theta_route)`` (the heading's error
to the route's, wrapped to (-pi, pi]); 0 at the even steps."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..base import Row, StateTerm, Weight
from .comfort import INITIAL
from .speed import ROUTE


class RouteConstants(NamedTuple):
    w_xy: torch.Tensor  # (1, T) sqrt(w_xy) at the odd steps, 0 at the even ones
    w_theta: torch.Tensor  # (1, T) the same for the heading


def odd_steps(T: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(1, T): 1 at the plan's odd steps (1, 3, ...), 0 at the even ones."""
    return (torch.arange(T, device=device) % 2 == 1).to(dtype)[None]


class RouteTracking(StateTerm):
    rows = (Row("lane_xy", "x"), Row("lane_xy", "y"), Row("lane_theta", "heading"))
    weights = (
        Weight("lane_xy", 10 * INITIAL, True, "DIPP's lateral tracking cost (scale 10)"),
        Weight("lane_theta", 100 * INITIAL, True, "DIPP's heading tracking cost (scale 100)"),
    )

    def constants(self, ctx, shared, geometry) -> RouteConstants:
        odd = odd_steps(shared.T, shared.dtype, shared.device)
        return RouteConstants(odd * shared.sw["lane_xy"], odd * shared.sw["lane_theta"])

    def residual(self, g, c):
        n = g.n[:, :, ROUTE]  # (B,T,2)
        wn = n * (g.off[:, :, ROUTE] * c.w_xy)[..., None]
        heading_error = g.th - torch.atan2(g.t_y[:, :, ROUTE], g.t_x[:, :, ROUTE])
        wrapped = torch.atan2(torch.sin(heading_error), torch.cos(heading_error))
        return [wn[..., 0], wn[..., 1], wrapped * c.w_theta], n

    def jacobian(self, g, c, n):
        zero = torch.zeros_like(g.v)
        w = c.w_xy * torch.ones_like(zero)
        d_x = torch.stack((w * n[..., 0] * n[..., 0], w * n[..., 0] * n[..., 1], zero, zero), -1)  # d(w d n_x)/dp = w n_x n^T
        d_y = torch.stack((w * n[..., 1] * n[..., 0], w * n[..., 1] * n[..., 1], zero, zero), -1)
        d_th = torch.stack((zero, zero, c.w_theta * torch.ones_like(zero), zero), -1)
        return [d_x, d_y, d_th]
