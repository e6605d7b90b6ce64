"""A minimal custom simulator in Python: a point vehicle in a straight corridor, three cameras looking
at a floor with a dark road band between two bright lines (the twin of examples/rust-sim).

Everything a simulator author writes is here: a `Simulator` subclass (state, step, expert, render)
and a `main` that hands it to the adapter loop of `equibridge_adapters.adapter`, which speaks the
protocol (info, control, lockstep actions, interventions, live parameters).

Run: python examples/python-sim/corridor_sim.py --id corridor-0 [--width 200 --height 66] [zenoh flags]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from equibridge_adapters.adapter import base_parser, run_adapter
from equibridge_adapters.simulator import RigConfig, Simulator
from equibridge_adapters.wire import camera_info

HALF_ROAD = 1.5  # half the road's width, m: beyond it the vehicle is off course
DT = 0.05
LENGTH = 60.0  # m of corridor to the finish
STEER_GAIN = 0.5  # steering -> lateral velocity (m/s per unit of steering at 1 m/s)
K_EXPERT = 0.8  # the expert steers back to the middle: steer = -K * lateral
SKY, ROAD, LINE, GRASS = (150, 190, 230), (70, 70, 75), (235, 235, 220), (80, 140, 60)


class Corridor(Simulator):
    def __init__(self, rig: RigConfig, speed: float) -> None:
        self.rig = rig
        self.speed = speed
        self.x = 0.0  # along the corridor, m
        self.y = 0.0  # across it (+ = right), m

    def _offsets(self) -> list[tuple[str, float]]:
        o = self.rig.camera_offset
        return [("left", -o), ("center", 0.0), ("right", o)]

    def family(self) -> str:
        return "ground"

    def name(self) -> str:
        return "example-corridor-py"

    def themes(self) -> list[str]:
        return ["corridor"]

    def cameras(self) -> list[dict]:
        # A camera at -o (left) sees what the vehicle would see at y = -o, where the expert steers
        # +K*o (right): the label correction is derived from the expert, as the protocol asks.
        def correction(dy: float) -> float:
            return -K_EXPERT * dy if self.rig.labels == "expert" else -0.05 * float(np.sign(dy))

        return [camera_info(name, (0.0, dy, 1.2), 0.0, -0.2, 0.0, 90.0, [correction(dy)])
                for name, dy in self._offsets()]

    def image_spec(self) -> dict:
        return {"width": self.rig.width, "height": self.rig.height, "encoding": "rgb8"}

    def actions(self) -> list[dict]:
        return [{"name": "steering", "unit": "1", "min": -1.0, "max": 1.0}]

    def dt(self) -> float:
        return DT

    def configure_rig(self, rig: RigConfig) -> None:
        self.rig = rig

    def reset(self, seed: int, theme: str, speed: float, noise_seed: int) -> None:
        self.speed = speed
        self.x = 0.0
        self.y = (seed % 7 - 3.0) * 0.15  # the seed decides where the vehicle starts across the road

    def step(self, action: Sequence[float]) -> None:
        steer = float(action[0]) if len(action) else 0.0
        self.x += self.speed * DT
        self.y += STEER_GAIN * self.speed * steer * DT

    def render(self) -> list[np.ndarray]:
        w, h = self.rig.width, self.rig.height
        # Rows below the horizon see the floor at distance 1.2 / tan(angle down).
        down = (0.2 + (np.arange(h) / h - 0.5) * 0.9)[:, None]
        sky = down <= 0.01
        dist = 1.2 / np.tan(np.where(sky, 1.0, down))
        spread = ((np.arange(w) / w - 0.5) * 2.0)[None, :]
        images = []
        for _, dy in self._offsets():
            across = np.abs(self.y + dy + dist * spread)
            img = np.empty((h, w, 3), np.uint8)
            img[:] = GRASS
            img[across < HALF_ROAD] = LINE
            img[across < HALF_ROAD - 0.15] = ROAD
            img[np.broadcast_to(sky, (h, w))] = SKY
            images.append(img)
        return images

    def expert_action(self) -> list[float]:
        return [min(max(-K_EXPERT * self.y, -1.0), 1.0)]

    def state(self) -> dict:
        return {"position": [self.x, self.y, 0.0], "yaw": 0.0, "speed": self.speed,
                "cross_track_error": self.y, "progress": min(max(self.x / LENGTH, 0.0), 1.0)}

    def off_course(self) -> bool:
        return abs(self.y) > HALF_ROAD

    def finished(self) -> bool:
        return self.x >= LENGTH


def make(args: argparse.Namespace) -> Simulator:
    rig = RigConfig(camera_offset=args.camera_offset, width=args.width, height=args.height, labels=args.labels)
    return Corridor(rig, args.speed)


def main(argv: Sequence[str] | None = None) -> int:
    p = base_parser("equibridge example: a corridor simulator in Python (family ground)", width=200,
                    height=66, speed=5.0, camera_offset=0.25)
    return run_adapter(make, p, argv)


if __name__ == "__main__":
    sys.exit(main())
