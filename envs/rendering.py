"""Frames of the testbed with the agents' overlays: planned trajectory, predictions, lane speed
limits, the stop line in its signal colour, and a HUD. Works offscreen (SDL_VIDEODRIVER=offscreen)
and in a window (lanechange.play blits the same frame).
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402  (pygame-ce, brought by highway-env)
from highway_env.envs.common.graphics import EnvViewer  # noqa: E402
from highway_env.road.graphics import RoadGraphics  # noqa: E402

from agents.base import PlanInfo  # noqa: E402
from envs.scene_extraction import EgoFrame  # noqa: E402

HUD_HEIGHT = 44
PLAN_COLOUR = (40, 200, 90)
PREDICTION_COLOUR = (90, 140, 255)
TEXT_COLOUR = (20, 20, 20)
SIGNAL_COLOURS = {"red": (220, 30, 30), "amber": (240, 170, 0), "green": (30, 170, 60)}
DECISIONS = {-1: "left", 0: "keep", 1: "right"}


class Renderer:
    """Draws an env (a LaneChangeEnv) into RGB frames of (height + HUD) x width x 3."""

    def __init__(self, env) -> None:
        if os.environ.get("SDL_VIDEODRIVER") == "dummy":
            raise RuntimeError("SDL_VIDEODRIVER=dummy makes highway-env draw black frames; use SDL_VIDEODRIVER=offscreen for headless runs")
        self.env = env.unwrapped
        self.env.config["offscreen_rendering"] = True
        self.viewer = EnvViewer(self.env)
        pygame.font.init()
        self.font = pygame.font.Font(None, 18)
        self.small = pygame.font.Font(None, 15)
        w, h = self.env.config["screen_width"], self.env.config["screen_height"]
        self.canvas = pygame.Surface((w, h + HUD_HEIGHT))

    @property
    def size(self) -> tuple[int, int]:
        return self.canvas.get_size()

    def draw(self, plan: PlanInfo | None = None, frame: EgoFrame | None = None, hud: list[str] | None = None) -> pygame.Surface:
        """Draw the current state; ``plan`` (in the ego frame ``frame`` it was made in) on top."""
        env, surf = self.env, self.viewer.sim_surface
        surf.move_display_window_to(self.viewer.window_position())
        RoadGraphics.display(env.road, surf)
        self._draw_signal(surf)
        if plan is not None and frame is not None:
            if plan.predictions is not None:
                for traj in np.asarray(plan.predictions):
                    self._polyline(surf, frame.to_world(traj[:, :2]), PREDICTION_COLOUR, 1)
            if plan.plan is not None:
                self._polyline(surf, frame.to_world(np.asarray(plan.plan)[:, :2]), PLAN_COLOUR, 3)
        RoadGraphics.display_traffic(env.road, surf, simulation_frequency=env.config["simulation_frequency"], offscreen=True)
        self._draw_limits(surf)
        self.canvas.fill((245, 245, 245))
        self.canvas.blit(surf, (0, 0))
        y = surf.get_height() + 4
        for line in hud or []:
            self.canvas.blit(self.font.render(line, True, TEXT_COLOUR), (6, y))
            y += 18
        return self.canvas

    def frame(self, plan: PlanInfo | None = None, frame: EgoFrame | None = None, hud: list[str] | None = None) -> np.ndarray:
        """The drawn state as an (H, W, 3) uint8 array."""
        canvas = self.draw(plan, frame, hud)
        return np.ascontiguousarray(pygame.surfarray.array3d(canvas).transpose(1, 0, 2))

    def _polyline(self, surf, points: np.ndarray, colour, width: int) -> None:
        pix = [surf.vec2pix(p) for p in points if np.all(np.isfinite(p))]
        if len(pix) >= 2:
            pygame.draw.lines(surf, colour, False, pix, width)

    def _draw_limits(self, surf) -> None:
        net = self.env.road.network
        x_left = self.viewer.window_position()[0] - surf.centering_position[0] * surf.get_width() / surf.scaling + 2
        for k in range(net.lanes_count):
            limit = net.get_lane(("0", "1", k)).speed_limit
            px, py = surf.pos2pix(x_left, net.lane_center(k))
            label = self.small.render(f"{limit:.0f} m/s", True, (255, 255, 255), (60, 60, 60))
            surf.blit(label, (px, py - label.get_height() // 2))

    def _draw_signal(self, surf) -> None:
        road = self.env.road
        sig = road.signal
        if sig is None:
            return
        colour = SIGNAL_COLOURS["red" if road.red_light() else "amber" if road.stop_requested() else "green"]
        net = road.network
        top = surf.pos2pix(sig.x, -net.lane_width / 2)
        bottom = surf.pos2pix(sig.x, net.lane_center(net.lanes_count - 1) + net.lane_width / 2)
        pygame.draw.line(surf, colour, top, bottom, 4)


def hud_lines(env, agent_name: str, seed: int, plan: PlanInfo | None, extra: str = "") -> list[str]:
    """The HUD: agent, seed, time, speed vs limit, lane, decision."""
    env = env.unwrapped
    ego = env.vehicle
    lane = ego.lane_index[2]
    limit = ego.lane.speed_limit
    decision = ""
    if plan is not None:
        decision = f"decision {DECISIONS.get(plan.alpha, plan.alpha)}"
        if plan.decision_final is not None:
            decision += " (" + " ".join(f"{p:.2f}" for p in np.asarray(plan.decision_final)) + ")"
    status = "CRASHED " if ego.crashed else ""
    return [
        f"{status}{agent_name} | {env.family} seed {seed} | t {env.time:5.1f} s | "
        f"speed {ego.speed:5.1f} m/s (limit {limit:.0f}) | lane {lane} | {decision}",
        extra,
    ]
