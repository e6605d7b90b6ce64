"""highway-env (family ground): the ego vehicle of racetrack-v0 (default) or highway-v0 with
continuous lateral control, three heading-up views offset laterally.

highway-env renders top-down and world-aligned (FACTS.md), so the adapter renders one larger
offscreen top-down image around the ego (pygame, `SDL_VIDEODRIVER=offscreen`: `dummy` gives
black images) and resamples it into each camera's heading-up view: image columns span
`VIEW_WIDTH_M` metres across the vehicle, rows span `VIEW_NEAR_M`..`VIEW_FAR_M` metres ahead
(anisotropic on purpose: a 66-row image then still shows 30 m of road ahead). The side cameras
are the same view shifted by ±camera_offset across the vehicle.

Coordinates: highway-env's plane has y pointing down the screen, so a lane's lateral coordinate
(`lane.local_coordinates(p)[1]`) is positive to the RIGHT of the direction of travel, which is
already the protocol's cross-track sign; world positions are reported as (x, -y) with yaw
= -heading so they follow the protocol's x east, y north, CCW-yaw frame. Steering needs no
conversion either: highway-env's positive steering turns towards +y, i.e. right.

Run: python -m equibridge_adapters.highway --id highway-0 [--scenario highway-v0] [zenoh flags]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings
from collections.abc import Sequence
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402

from .adapter import base_parser, run_adapter  # noqa: E402
from .extras import optional_import, require  # noqa: E402
from .simulator import RigConfig, SimError, Simulator  # noqa: E402
from .wire import camera_info  # noqa: E402

gym = optional_import("gymnasium", "highway")
highway_env = optional_import("highway_env", "highway")  # registers the environments
graphics = optional_import("highway_env.envs.common.graphics", "highway")

DT = 0.1
DEFAULT_SPEED = 8.0
SCENARIOS = ["racetrack-v0", "highway-v0"]
THEMES = ["day"]
STEERING_RANGE = math.pi / 4  # highway-env's ContinuousAction default, rad at |action| = 1
VIEW_WIDTH_M, VIEW_NEAR_M, VIEW_FAR_M = 16.0, -2.0, 30.0
SOURCE_SCALING = 10.0  # px per metre of the top-down render
PAPER_SIDE_CORRECTION = 0.05  # the paper's ground label correction
HFOV_DEG = 2 * math.degrees(math.atan2(VIEW_WIDTH_M / 2, VIEW_FAR_M))  # nominal, for SimInfo


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi



def lane_keeping_steering(speed: float, lat: float, course_error: float, kappa: float, length: float) -> float:
    """The expert's law: normalised steering for a car `lat` m right of the lane centre whose
    course is `course_error` rad off the lane's heading, where the lane curves by `kappa` 1/m."""
    v = max(speed, 1.0)
    heading_rate = v * kappa + 2.5 * _wrap(math.asin(float(np.clip(-0.8 * lat / v, -1, 1))) - course_error)
    slip = math.asin(float(np.clip(length / 2 / v * heading_rate, -1, 1)))
    steering = math.atan(2 * math.tan(slip))
    return float(np.clip(steering / STEERING_RANGE, -1.0, 1.0))


def side_correction(y: float, labels: str, length: float) -> float:
    """Label correction of a camera `y` m left of the axis: with "expert", the expert's steering
    for a car standing there (`y` m left of the lane centre, on course, on a straight lane, at the
    default speed) less its steering on the centre line."""
    if labels == "paper":
        return math.copysign(PAPER_SIDE_CORRECTION, y) if y else 0.0
    return (lane_keeping_steering(DEFAULT_SPEED, -y, 0.0, 0.0, length)
            - lane_keeping_steering(DEFAULT_SPEED, 0.0, 0.0, 0.0, length))

class HighwaySim(Simulator):
    """highway-env ego vehicle in lockstep; expert = lane keeping on the starting lane index."""

    def __init__(self, rig: RigConfig, scenario: str = "racetrack-v0", vehicles: int | None = None) -> None:
        if scenario not in SCENARIOS:
            raise SimError(f"unknown scenario {scenario!r} (expected one of {SCENARIOS})")
        self.rig = rig
        self.scenario = scenario
        cfg: dict[str, Any] = {
            "action": {"type": "ContinuousAction", "longitudinal": False, "lateral": True},
            "simulation_frequency": 20,
            "policy_frequency": int(round(1 / DT)),
            "duration": 10**9,
            "offscreen_rendering": True,
            # The adapter renders its own views; the cheapest observation keeps env.step fast.
            "observation": {"type": "Kinematics", "vehicles_count": 1, "features": ["x", "y"]},
        }
        if scenario == "racetrack-v0":
            cfg.update({"other_vehicles": 0 if vehicles is None else vehicles, "terminate_off_road": False})
        else:
            cfg.update({"vehicles_count": 20 if vehicles is None else vehicles, "lanes_count": 4})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = gym.make(scenario, config=cfg, disable_env_checker=True).unwrapped
        self.speed = DEFAULT_SPEED
        self.viewer: graphics.EnvViewer | None = None
        self._viewer_size = 0
        self.travelled = 0.0
        self.route_length = 1.0
        self.lane_id = 0
        self._crashed = False
        self.reset(0, THEMES[0], DEFAULT_SPEED, 0)

    # --- helpers ----------------------------------------------------------------------------

    @property
    def ego(self) -> Any:
        return self.env.vehicle

    def _ref_lane(self) -> Any:
        """The lane the car should keep: the starting lane id on the ego's current road edge."""
        a, b, _ = self.ego.lane_index
        lanes = self.env.road.network.graph[a][b]
        return lanes[min(self.lane_id, len(lanes) - 1)]

    def _local(self) -> tuple[float, float, Any]:
        lane = self._ref_lane()
        s, lat = lane.local_coordinates(self.ego.position)
        return float(s), float(lat), lane

    def _route_length(self) -> float:
        """One lap of the racetrack along lane 0, or the whole straight road of highway-v0."""
        net = self.env.road.network
        if self.scenario == "racetrack-v0":
            return float(sum(lanes[0].length for a in net.graph for lanes in net.graph[a].values()))
        return float(sum(lanes[0].length for a in net.graph for lanes in net.graph[a].values())) - 100.0

    def _ensure_viewer(self) -> None:
        reach = math.hypot(VIEW_WIDTH_M / 2 + 3.5, max(VIEW_FAR_M, -VIEW_NEAR_M))
        size = int(2 * reach * SOURCE_SCALING) + 4
        if self.viewer is not None and self._viewer_size == size:
            return
        if self.viewer is not None:
            self.viewer.close()
        self.viewer = graphics.EnvViewer(self.env, config=dict(self.env.config, screen_width=size, screen_height=size,
                                                      scaling=SOURCE_SCALING, centering_position=[0.5, 0.5],
                                                      offscreen_rendering=True, render_agent=False))
        self._viewer_size = size

    # --- Simulator --------------------------------------------------------------------------

    def family(self) -> str:
        return "ground"

    def name(self) -> str:
        return f"highway-env-{self.scenario.removesuffix('-v0')}"

    def themes(self) -> list[str]:
        return list(THEMES)

    def cameras(self) -> list[dict]:
        o = self.rig.camera_offset
        # A top-down view looks straight down (pitch π/2) from above the vehicle.
        return [camera_info(n, [0.0, y, 10.0], 0.0, math.pi / 2, 0.0, HFOV_DEG,
                            [side_correction(y, self.rig.labels, self.ego.LENGTH)])
                for n, y in (("left", o), ("center", 0.0), ("right", -o))]

    def image_spec(self) -> dict:
        return {"width": self.rig.width, "height": self.rig.height, "encoding": "rgb8"}

    def actions(self) -> list[dict]:
        return [{"name": "steering", "unit": "normalized", "min": -1.0, "max": 1.0}]

    def dt(self) -> float:
        return DT

    def configure_rig(self, rig: RigConfig) -> None:
        if not (8 <= rig.width <= 1024 and 8 <= rig.height <= 1024):
            raise SimError(f"invalid setting width/height: {rig.width}x{rig.height}")
        self.rig = rig

    def reset(self, seed: int, theme: str, speed: float, noise_seed: int) -> None:
        if theme not in THEMES:
            raise SimError(f"unknown theme {theme!r} (expected one of {THEMES})")
        self.env.reset(seed=int(seed) % 2**32)
        self.speed = float(speed)
        self.ego.speed = self.speed
        if hasattr(self.ego, "target_speed"):
            self.ego.target_speed = self.speed
        self.lane_id = int(self.ego.lane_index[2])
        self.travelled = 0.0
        self.route_length = max(self._route_length(), 1.0)
        self._crashed = False
        self._ensure_viewer()

    def step(self, action: Sequence[float]) -> None:
        steer = float(action[0]) if len(action) else 0.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env.step(np.array([steer], dtype=np.float32))
        ego = self.ego
        # highway-env freezes a crashed car; the adapter counts the intervention (via
        # off_course) and lets the expert drive on instead of ending the episode.
        self._crashed = bool(ego.crashed)
        ego.crashed = False
        ego.speed = self.speed  # lateral-only control: constant speed
        s, lat, lane = self._local()
        self.travelled += self.speed * DT * math.cos(_wrap(ego.heading - lane.heading_at(s)))

    def render(self) -> list[np.ndarray]:
        self._ensure_viewer()
        v = self.viewer
        v.display()
        src = v.get_image()  # H x W x 3, world-aligned, y down
        surf = v.sim_surface
        origin = np.array(surf.origin, dtype=np.float64)
        h, w = self.rig.height, self.rig.width
        ego = self.ego
        hd = float(ego.heading)
        fwd = np.array([math.cos(hd), math.sin(hd)])
        right = np.array([-math.sin(hd), math.cos(hd)])  # +y is right of travel in highway-env
        f = VIEW_FAR_M - (np.arange(h) + 0.5) / h * (VIEW_FAR_M - VIEW_NEAR_M)
        lat = -VIEW_WIDTH_M / 2 + (np.arange(w) + 0.5) / w * VIEW_WIDTH_M
        base = (ego.position[None, None, :] + f[:, None, None] * fwd[None, None, :]
                + lat[None, :, None] * right[None, None, :])
        out = []
        sh, sw = src.shape[:2]
        for cam in self.cameras():
            left_offset = cam["pose"]["position"][1]
            pts = base - left_offset * right[None, None, :]
            px = np.clip(((pts[..., 0] - origin[0]) * surf.scaling).astype(np.int64), 0, sw - 1)
            py = np.clip(((pts[..., 1] - origin[1]) * surf.scaling).astype(np.int64), 0, sh - 1)
            out.append(np.ascontiguousarray(src[py, px]))
        return out

    def expert_action(self) -> list[float]:
        """Lane keeping: curvature feedforward plus feedback on the heading error and on the
        lateral offset, converted through highway-env's kinematic bicycle to a steering angle."""
        s, lat, lane = self._local()
        kappa = _wrap(lane.heading_at(s + 1.0) - lane.heading_at(s - 1.0)) / 2.0
        # The kinematic bicycle moves along heading + slip angle, not along its heading.
        prev_steer = float(getattr(self.ego, "action", {}).get("steering", 0.0))
        course_error = _wrap(self.ego.heading + math.atan(0.5 * math.tan(prev_steer)) - lane.heading_at(s))
        return [lane_keeping_steering(self.speed, lat, course_error, kappa, self.ego.LENGTH)]

    def state(self) -> dict:
        s, lat, lane = self._local()
        x, y = self.ego.position
        return {"position": [float(x), float(-y), 0.0], "yaw": _wrap(-float(self.ego.heading)),
                "speed": float(self.ego.speed), "cross_track_error": lat,
                "progress": float(np.clip(self.travelled / self.route_length, 0.0, 1.0))}

    def off_course(self) -> bool:
        s, lat, lane = self._local()
        return self._crashed or abs(lat) > lane.width_at(s) / 2 or not self.ego.on_road

    def finished(self) -> bool:
        return self.travelled >= self.route_length

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None
        self.env.close()


def main(argv: Sequence[str] | None = None) -> int:
    require(gym, highway_env, graphics)
    p = base_parser("equibridge highway-env simulator (family ground)", width=200, height=66,
                    speed=DEFAULT_SPEED, camera_offset=0.5)
    p.add_argument("--scenario", choices=SCENARIOS, default="racetrack-v0", help="highway-env environment")
    p.add_argument("--vehicles", type=int, default=None,
                   help="other vehicles (default: none on the racetrack, 20 on the highway)")

    def make(args: argparse.Namespace) -> HighwaySim:
        return HighwaySim(RigConfig(args.camera_offset, args.width, args.height, args.labels),
                          args.scenario, args.vehicles)

    return run_adapter(make, p, argv)


if __name__ == "__main__":
    sys.exit(main())
