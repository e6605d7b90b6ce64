"""The `Simulator` interface (as Rust's `sim::simulator`): everything the adapter loop needs from
a simulator, and nothing of Zenoh."""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


class SimError(Exception):
    """A simulator refused a request (unknown theme, invalid setting); becomes `bad_request`."""


@dataclass
class RigConfig:
    """Rig and image settings; live parameters change them at the next reset."""

    camera_offset: float
    width: int
    height: int
    # Where each camera's label correction comes from: "expert" (the simulator's expert response
    # to that camera's displacement, as the Rust simulators do) or "paper" (the paper's constants).
    labels: str = "expert"


class Simulator(abc.ABC):
    """Everything the adapter loop needs from a simulator, and nothing of Zenoh (mirrors the Rust
    `Simulator` trait). Implementations are deterministic for a given reset and action sequence.

    Conventions (PROTOCOL.md): world x east, y north, z up, yaw CCW +; cross-track error signed,
    + = vehicle right of the path; ground steering in [-1, 1], + = turn right; flying actions
    [δyaw rad/step clockwise +, δz m/step downward +].
    """

    @abc.abstractmethod
    def family(self) -> str:
        """"ground" or "flying"."""

    @abc.abstractmethod
    def name(self) -> str:
        """Implementation name for SimInfo.simulator, e.g. "mujoco-car"."""

    @abc.abstractmethod
    def themes(self) -> list[str]:
        """Themes accepted by reset; the first is the default."""

    @abc.abstractmethod
    def cameras(self) -> list[dict]:
        """CameraInfo maps (see `camera_info`), in the order of rendered images."""

    @abc.abstractmethod
    def image_spec(self) -> dict:
        """{"width", "height", "encoding": "rgb8"}."""

    @abc.abstractmethod
    def actions(self) -> list[dict]:
        """ActionSpec maps {"name", "unit", "min", "max"}."""

    @abc.abstractmethod
    def dt(self) -> float:
        """Simulated seconds per step."""

    @abc.abstractmethod
    def configure_rig(self, rig: RigConfig) -> None:
        """Apply a rig/image size for the next rendered frame; raise SimError if impossible."""

    @abc.abstractmethod
    def reset(self, seed: int, theme: str, speed: float, noise_seed: int) -> None:
        """Start an episode at the start of the route given by `seed`."""

    @abc.abstractmethod
    def step(self, action: Sequence[float]) -> None:
        """Advance one dt applying `action` (already clamped to the action ranges)."""

    @abc.abstractmethod
    def render(self) -> list[np.ndarray]:
        """One HxWx3 uint8 array per camera, in `cameras()` order."""

    @abc.abstractmethod
    def expert_action(self) -> list[float]:
        """The expert's action for the current state."""

    @abc.abstractmethod
    def state(self) -> dict:
        """{"position": [x, y, z], "yaw", "speed", "cross_track_error" (+ = right), "progress"},
        and for flying vehicles "vertical_error" (+ = above the reference path)."""

    @abc.abstractmethod
    def off_course(self) -> bool:
        """Ground: out of the lane; flying: more than 2.5 m from the reference."""

    @abc.abstractmethod
    def finished(self) -> bool:
        """Whether the route is complete."""

    def close(self) -> None:  # noqa: B027  (an optional hook: most simulators hold nothing to release)
        """Release renderers and files; called once at exit."""
