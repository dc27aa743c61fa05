"""Vehicles of the testbed: IDM/MOBIL traffic that respects lane speed limits and red lights, and
the ego, which carries the same IDM/MOBIL 'brain' (used by the idm agent) but is driven by the
action it is given.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

STOP_GAP = 1.0  # m: how far before the line a vehicle aims to stop
MAX_STOP_DECEL = 5.0  # m/s^2: beyond this a vehicle cannot stop for a red light and goes through


class TrafficVehicle(IDMVehicle):
    """IDM/MOBIL whose desired speed is ``speed_factor`` times its lane's limit, which stops for red.

    The red light acts like a stopped vehicle at the stop line, unless stopping would need more
    than ``MAX_STOP_DECEL`` (the vehicle is then already committed and goes through).
    """

    MIN_SPEED = 0.0

    def __init__(self, road, position, heading=0.0, speed=0.0, speed_factor: float = 1.0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.speed_factor = speed_factor
        self.check_collisions = False

    def configure_idm(self, params: dict) -> None:
        """Per-instance overrides of the IDM/MOBIL class constants (see envs.config.IDM_KEYS)."""
        for key, value in params.items():
            setattr(self, key, value)

    def desired_speed(self, vehicle: Vehicle) -> float:
        limit = vehicle.lane.speed_limit if vehicle.lane is not None else 30.0
        return getattr(vehicle, "speed_factor", 1.0) * limit

    def acceleration(self, ego_vehicle=None, front_vehicle=None, rear_vehicle=None) -> float:
        """IDM toward the desired speed, behind ``front_vehicle`` and before a red stop line."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0.0
        v0 = self.desired_speed(ego_vehicle)
        v = max(ego_vehicle.speed, 0.0)
        if v0 < 0.1:  # a stalled vehicle: brake to a stop and stay
            return -min(self.COMFORT_ACC_MAX, v / 0.1) if v > 0 else 0.0
        acc = self.COMFORT_ACC_MAX * (1 - np.power(v / v0, self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acc -= self.COMFORT_ACC_MAX * np.power(self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2)
        road = ego_vehicle.road
        if getattr(road, "stop_requested", None) is not None and road.stop_requested():
            d_line = road.signal.x - (ego_vehicle.position[0] + ego_vehicle.LENGTH / 2) - STOP_GAP
            if d_line > -STOP_GAP and v * v <= 2 * MAX_STOP_DECEL * max(d_line, 0.01) + 1.0:
                ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
                d_star = 1.0 + v * self.TIME_WANTED + v * v / (2 * np.sqrt(ab))
                stop_acc = self.COMFORT_ACC_MAX * (1 - np.power(v / v0, self.DELTA) - (d_star / max(d_line, 0.1)) ** 2)
                acc = min(acc, stop_acc)
        return float(acc)

    def decide(self) -> dict:
        """The IDM/MOBIL command for the current state (updates the lane-change state)."""
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = float(np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acc = self.acceleration(self, front, rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acc = min(acc, self.acceleration(self, front, rear))
        return {"steering": steering, "acceleration": float(np.clip(acc, -self.ACC_MAX, self.ACC_MAX))}

    def act(self, action=None) -> None:
        if self.crashed:
            return
        Vehicle.act(self, self.decide())

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


class EgoColour:
    """The ego is drawn green, red once crashed (highway-env reads ``vehicle.color``)."""

    @property
    def color(self) -> tuple[int, int, int]:
        return (200, 0, 0) if self.crashed else (50, 200, 0)


class EgoVehicle(EgoColour, TrafficVehicle):
    """The controlled vehicle for continuous actions: it executes the (acceleration, steering) it is
    given and holds it between policy steps. :meth:`decide` gives the IDM/MOBIL command instead."""

    def __init__(self, road, position, heading=0.0, speed=0.0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.check_collisions = True

    def act(self, action=None) -> None:
        if action:
            Vehicle.act(self, action)


class EgoMDPVehicle(EgoColour, MDPVehicle):
    """The controlled vehicle for DiscreteMetaAction (RL agents): highway-env's MDPVehicle, no reversing."""

    MIN_SPEED = 0.0

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0
