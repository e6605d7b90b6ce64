"""MuJoCo car (family ground): a kinematic bicycle car in the right lane of a seeded closed-loop
two-lane road, three forward cameras rendered offscreen by MuJoCo.

The car is a mocap body moved kinematically each step: the expert and the learner only need a
reproducible vehicle, and FACTS.md records that light physics wheels went NaN without tuning.
The scene (road boxes, lane markings, roadside objects, camera rig) is generated as MJCF from the
seed, theme and rig, and recompiled only when one of them changes.

Run: python -m equibridge_adapters.mujoco_car --id mujoco-0 [--width 200 --height 66] [zenoh flags]
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import sys
from collections.abc import Sequence

import numpy as np

from .adapter import base_parser, run_adapter
from .extras import optional_import, require
from .geometry import Loop, seeded_loop, wrap_angle
from .simulator import RigConfig, SimError, Simulator
from .wire import camera_info


def _choose_gl() -> None:
    """MuJoCo reads MUJOCO_GL at import: prefer EGL, else OSMesa (both software here, identical
    images per FACTS.md). A user's own MUJOCO_GL is respected."""
    if "MUJOCO_GL" in os.environ:
        return
    try:
        ctypes.CDLL("libEGL.so.1")
        os.environ["MUJOCO_GL"] = "egl"
    except OSError:
        os.environ["MUJOCO_GL"] = "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


_choose_gl()
mujoco = optional_import("mujoco", "mujoco")  # must follow MUJOCO_GL

DT = 0.1
DEFAULT_SPEED = 8.0
LANE_WIDTH = 3.5
MAX_CURVATURE = 0.2  # 1/m at full steering: a 5 m turning radius
CAMERA_X, CAMERA_HEIGHT, CAMERA_PITCH, HFOV_DEG = 1.2, 1.4, 0.105, 65.0
PAPER_SIDE_CORRECTION = 0.05  # the paper's ground label correction
THEMES = ["rural", "urban"]


def _f(v: Sequence[float]) -> str:
    return " ".join(f"{x:.4f}" for x in v)


def scene_xml(road: Loop, seed: int, theme: str, rig: RigConfig) -> str:
    """MJCF of the road, markings, roadside objects and the car with its three cameras."""
    rng = np.random.default_rng([seed, THEMES.index(theme)])
    urban = theme == "urban"
    geoms: list[str] = []

    def box(pos: Sequence[float], yaw: float, size: Sequence[float], rgba: str) -> None:
        geoms.append(f'<geom type="box" pos="{_f(pos)}" euler="0 0 {yaw:.5f}" size="{_f(size)}" '
                     f'rgba="{rgba}" contype="0" conaffinity="0"/>')

    # Road surface, edge lines and dashed centre line, as boxes along a subsampled axis.
    step = 4
    pts = road.pts[::step]
    nxt = np.roll(pts, -1, axis=0)
    half = LANE_WIDTH
    asphalt = "0.22 0.22 0.24 1" if urban else "0.28 0.28 0.28 1"
    for i, (a, b) in enumerate(zip(pts, nxt, strict=True)):
        d = b - a
        seg = float(np.hypot(*d))
        yaw = math.atan2(d[1], d[0])
        mid = (a + b) / 2
        right = np.array([math.sin(yaw), -math.cos(yaw)])
        box([mid[0], mid[1], 0.01], yaw, [seg / 2 + 0.08, half + 0.4, 0.01], asphalt)
        for side in (-1, 1):
            e = mid + side * (half - 0.15) * right
            box([e[0], e[1], 0.022], yaw, [seg / 2 + 0.02, 0.08, 0.002], "0.95 0.95 0.95 1")
            if urban:  # sidewalks
                w = mid + side * (half + 1.6) * right
                box([w[0], w[1], 0.08], yaw, [seg / 2 + 0.05, 1.2, 0.08], "0.62 0.60 0.58 1")
        if i % 2 == 0:
            box([mid[0], mid[1], 0.022], yaw, [seg / 2 * 0.6, 0.07, 0.002], "0.95 0.85 0.2 1")

    # Roadside objects, kept clear of the road by their distance to every axis point.
    def clear(p: np.ndarray, margin: float) -> bool:
        return float(np.min(np.sum((road.pts - p) ** 2, axis=1))) > margin**2

    n_obj = 70 if urban else 90
    placed = 0
    tries = 0
    while placed < n_obj and tries < 2000:
        tries += 1
        s = rng.uniform(0, road.length)
        i = int(np.searchsorted(road.cum, s) % len(road.pts))
        side = rng.choice([-1.0, 1.0])
        dist = rng.uniform(7.0, 22.0) if urban else rng.uniform(6.0, 30.0)
        p = road.pts[i] + side * dist * road.normals_right()[i]
        if not clear(p, 6.0 if not urban else 6.5):
            continue
        placed += 1
        if urban:
            kind = rng.uniform()
            if kind < 0.75:
                w, dp, hgt = rng.uniform(3, 7), rng.uniform(3, 7), rng.uniform(5, 25)
                c = rng.uniform(0.35, 0.8, 3)
                box([p[0], p[1], hgt / 2], rng.uniform(0, np.pi), [w / 2, dp / 2, hgt / 2], f"{_f(c)} 1")
            else:
                geoms.append(f'<geom type="cylinder" pos="{_f([p[0], p[1], 2.5])}" size="0.12 2.5" '
                             f'rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>')
        else:
            hgt = rng.uniform(2.0, 5.0)
            geoms.append(f'<geom type="cylinder" pos="{_f([p[0], p[1], hgt / 2])}" size="0.2 {hgt / 2:.3f}" '
                         f'rgba="0.4 0.27 0.15 1" contype="0" conaffinity="0"/>')
            r = rng.uniform(1.0, 2.2)
            g = rng.uniform(0.3, 0.55)
            geoms.append(f'<geom type="sphere" pos="{_f([p[0], p[1], hgt + r * 0.7])}" size="{r:.3f}" '
                         f'rgba="0.12 {g:.3f} 0.1 1" contype="0" conaffinity="0"/>')
    if not urban:  # hills far away
        for _ in range(10):
            ang = rng.uniform(0, 2 * np.pi)
            rad = road.length / (2 * np.pi) + rng.uniform(60, 120)
            sz = rng.uniform(25, 50)
            geoms.append(f'<geom type="ellipsoid" pos="{_f([rad * math.cos(ang), rad * math.sin(ang), 0])}" '
                         f'size="{sz:.1f} {sz:.1f} {sz * rng.uniform(0.3, 0.6):.1f}" rgba="0.25 0.45 0.2 1" '
                         f'contype="0" conaffinity="0"/>')

    fovy = math.degrees(2 * math.atan(math.tan(math.radians(HFOV_DEG / 2)) * rig.height / rig.width))
    sp, cp = math.sin(CAMERA_PITCH), math.cos(CAMERA_PITCH)
    cams = "".join(
        f'<camera name="{n}" pos="{_f([CAMERA_X, y, CAMERA_HEIGHT])}" xyaxes="0 -1 0 {sp:.5f} 0 {cp:.5f}" '
        f'fovy="{fovy:.4f}"/>'
        for n, y in (("left", rig.camera_offset), ("center", 0.0), ("right", -rig.camera_offset)))
    ground_rgb = ("0.45 0.45 0.45", "0.5 0.5 0.5") if urban else ("0.22 0.45 0.18", "0.27 0.52 0.2")
    return f"""<mujoco model="equibridge-road">
  <compiler angle="radian"/>
  <visual>
    <global offwidth="{max(rig.width, 64)}" offheight="{max(rig.height, 64)}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.001"/>
    <headlight ambient="0.55 0.55 0.55" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.95" rgb2="0.95 0.97 1"
             width="32" height="32"/>
    <texture name="ground" type="2d" builtin="checker" rgb1="{ground_rgb[0]}" rgb2="{ground_rgb[1]}"
             width="64" height="64"/>
    <material name="ground" texture="ground" texrepeat="150 150"/>
  </asset>
  <worldbody>
    <geom type="plane" size="400 400 0.1" material="ground" contype="0" conaffinity="0"/>
    {"".join(geoms)}
    <body name="car" mocap="true" pos="0 0 0">
      <geom type="box" pos="-0.6 0 0.6" size="1.9 0.85 0.5" rgba="0.7 0.1 0.1 1" contype="0" conaffinity="0"/>
      {cams}
    </body>
  </worldbody>
</mujoco>"""



def look_ahead(speed: float) -> float:
    """The expert's look-ahead distance, m: growing with speed."""
    return max(5.0, 0.9 * speed)


def pursuit_steering(alpha: float, dist: float) -> float:
    """The expert's law: normalised steering (+ right) of pure pursuit towards a point `dist` m
    away at bearing `alpha` (rad, CCW +) from the heading."""
    kappa = 2.0 * math.sin(alpha) / max(dist, 1e-6)
    return float(np.clip(-kappa / MAX_CURVATURE, -1.0, 1.0))


def side_correction(y: float, labels: str) -> float:
    """Label correction of a camera `y` m left of the axis: with "expert", the expert's steering
    for a car standing there on a straight lane, heading along it, at the default speed (the
    look-ahead point is then `y` m to its right), less its steering on the centre line."""
    if labels == "paper":
        return math.copysign(PAPER_SIDE_CORRECTION, y) if y else 0.0
    ld = look_ahead(DEFAULT_SPEED)
    return pursuit_steering(math.atan2(-y, ld), math.hypot(ld, y)) - pursuit_steering(0.0, ld)

class MujocoCar(Simulator):
    """Kinematic bicycle car on a MuJoCo-rendered road; expert = pure pursuit on the lane centre."""

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        self._key: tuple | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.renderer: mujoco.Renderer | None = None
        self.road = seeded_loop(0)
        self.ref = self.road.offset(LANE_WIDTH / 2)
        self.speed = DEFAULT_SPEED
        self.x = self.y = self.yaw = 0.0
        self.travelled = 0.0
        self.last_s = 0.0
        self._proj = None
        self._build(0, THEMES[0])
        self._place_at_start()

    # --- scene ------------------------------------------------------------------------------

    def _build(self, seed: int, theme: str) -> None:
        key = (seed, theme, self.rig.camera_offset, self.rig.width, self.rig.height)
        if key == self._key:
            return
        self.road = seeded_loop(seed)
        self.ref = self.road.offset(LANE_WIDTH / 2)
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.road, seed, theme, self.rig))
        self.data = mujoco.MjData(self.model)
        if self.renderer is not None:
            self.renderer.close()
        self.renderer = mujoco.Renderer(self.model, height=self.rig.height, width=self.rig.width)
        self._cam_ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, n)
                         for n in ("left", "center", "right")]
        self._key = key

    def _place_at_start(self) -> None:
        p = self.ref.point_at(0.0)
        self.x, self.y = float(p[0]), float(p[1])
        self.yaw = self.ref.heading_at(0.0)
        self.travelled = 0.0
        self._proj = self.ref.project(np.array([self.x, self.y]))
        self.last_s = self._proj.s
        self._sync()

    def _sync(self) -> None:
        self.data.mocap_pos[0] = [self.x, self.y, 0.0]
        self.data.mocap_quat[0] = [math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2)]
        mujoco.mj_forward(self.model, self.data)

    # --- Simulator --------------------------------------------------------------------------

    def family(self) -> str:
        return "ground"

    def name(self) -> str:
        return "mujoco-car"

    def themes(self) -> list[str]:
        return list(THEMES)

    def cameras(self) -> list[dict]:
        o = self.rig.camera_offset
        return [camera_info(n, [CAMERA_X, y, CAMERA_HEIGHT], 0.0, CAMERA_PITCH, 0.0, HFOV_DEG,
                            [side_correction(y, self.rig.labels)])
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
        self.speed = float(speed)
        self._build(seed, theme)
        self._place_at_start()

    def step(self, action: Sequence[float]) -> None:
        steer = float(action[0]) if len(action) else 0.0
        kappa = -steer * MAX_CURVATURE  # + steering = right = clockwise
        v = self.speed
        yaw_mid = self.yaw + 0.5 * v * kappa * DT
        self.x += v * math.cos(yaw_mid) * DT
        self.y += v * math.sin(yaw_mid) * DT
        self.yaw = wrap_angle(self.yaw + v * kappa * DT)
        self._proj = self.ref.project(np.array([self.x, self.y]))
        ds = self._proj.s - self.last_s
        L = self.ref.length
        if ds < -L / 2:
            ds += L
        elif ds > L / 2:
            ds -= L
        self.travelled += ds
        self.last_s = self._proj.s
        self._sync()

    def render(self) -> list[np.ndarray]:
        out = []
        for cid in self._cam_ids:
            self.renderer.update_scene(self.data, camera=cid)
            out.append(self.renderer.render())
        return out

    def expert_action(self) -> list[float]:
        """Pure pursuit on the right-lane centre, look-ahead growing with speed."""
        ld = look_ahead(self.speed)
        target = self.ref.point_at(self._proj.s + ld)
        dx, dy = target[0] - self.x, target[1] - self.y
        return [pursuit_steering(math.atan2(dy, dx) - self.yaw, math.hypot(dx, dy))]

    def state(self) -> dict:
        return {"position": [self.x, self.y, 0.0], "yaw": self.yaw, "speed": self.speed,
                "cross_track_error": self._proj.lateral,
                "progress": float(np.clip(self.travelled / self.ref.length, 0.0, 1.0))}

    def off_course(self) -> bool:
        return abs(self._proj.lateral) > 0.5 * LANE_WIDTH

    def finished(self) -> bool:
        return self.travelled >= self.ref.length

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def make(args: argparse.Namespace) -> MujocoCar:
    return MujocoCar(RigConfig(camera_offset=args.camera_offset, width=args.width, height=args.height,
                                labels=args.labels))


def main(argv: Sequence[str] | None = None) -> int:
    require(mujoco)
    p = base_parser("equibridge MuJoCo car simulator (family ground)", width=200, height=66,
                    speed=DEFAULT_SPEED, camera_offset=0.25)
    return run_adapter(make, p, argv)


if __name__ == "__main__":
    sys.exit(main())
