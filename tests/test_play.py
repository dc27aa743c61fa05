import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pygame
import pytest

from agents.base import PlanInfo
from envs.rendering import PLAN_COLOUR
from lanechange.play import KEYS_HELP, Player

SHORT = {"duration": 3.0, "traffic_density": 0.0}


@pytest.fixture
def player():
    return Player("idm", "dense", seed=5, scenario_config=SHORT)


def test_pause_single_step_and_restart_with_the_next_seed(player):
    player.handle_key(pygame.K_SPACE)
    t = player.env.unwrapped.time
    assert not player.step() and player.env.unwrapped.time == t
    player.handle_key(pygame.K_PERIOD)
    assert player.env.unwrapped.time == pytest.approx(t + 0.1)
    player.handle_key(pygame.K_n)
    assert player.seed == 6 and player.env.unwrapped.time == 0


def test_spawn_slow_vehicle_ahead_in_the_ego_lane(player):
    ego = player.env.unwrapped.vehicle
    before = len(player.env.unwrapped.road.vehicles)
    player.handle_key(pygame.K_s)
    vehicles = player.env.unwrapped.road.vehicles
    assert len(vehicles) == before + 1
    new = vehicles[-1]
    assert new.lane_index == ego.lane_index and new.position[0] > ego.position[0]


def test_manual_takeover_changes_lane_with_the_arrow_keys(player):
    start = player.env.unwrapped.vehicle.lane_index[2]
    player.handle_key(pygame.K_m)
    assert player.manual
    player.handle_key(pygame.K_LEFT if start > 0 else pygame.K_RIGHT)
    for _ in range(25):
        player.step()
    assert player.env.unwrapped.vehicle.lane_index[2] != start


def test_frames_are_drawn_with_the_plan_overlay(player):
    player.step()
    frame = player.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.std() > 10
    player.plan = PlanInfo(plan=np.stack((np.linspace(0, 60, 30), np.linspace(0, 4, 30)), axis=-1), alpha=-1)
    with_plan = player.render()
    green = np.all(with_plan == np.array(PLAN_COLOUR, dtype=np.uint8), axis=-1).sum()
    assert green > 100 and np.all(frame == np.array(PLAN_COLOUR, dtype=np.uint8), axis=-1).sum() == 0


def _play(*args):
    return subprocess.run(
        [sys.executable, "-m", "lanechange.play", *args],
        capture_output=True,
        text=True,
        timeout=180,
        env={**__import__("os").environ, "SDL_VIDEODRIVER": "offscreen"},
    )


def test_headless_video_is_written_and_not_black(tmp_path):
    path = tmp_path / "clip.mp4"
    res = _play("--headless", "--video", str(path), "--scenario", "slow-leader", "--scenario-config", '{"duration": 2.0}')
    assert res.returncode == 0, res.stderr
    frames = imageio.mimread(path)
    assert len(frames) == 21
    assert all(f.mean() > 40 and f.std() > 10 for f in frames)


def test_unwritable_video_path_is_refused_before_simulating(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    res = _play("--headless", "--video", str(blocker / "x.mp4"))
    assert res.returncode == 2 and "cannot write" in res.stderr and "Traceback" not in res.stderr
    res = _play("--headless", "--video", str(tmp_path / "x.mp4"), "--agent", "nobody")
    assert res.returncode == 2 and "unknown agent 'nobody'; valid:" in res.stderr


def test_help_lists_the_keys():
    res = _play("--help")
    assert res.returncode == 0 and "spawn a slow vehicle" in res.stdout and "manual control" in res.stdout
    assert "pause" in KEYS_HELP
