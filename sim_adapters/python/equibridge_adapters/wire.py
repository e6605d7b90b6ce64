"""Wire messages (as Rust's `bridge::wire`): the schema version, the vocabulary of the messages
(reject kinds, drivers, caps), the decoded reset request, the reject error, and helpers that build
messages as plain CBOR-encodable values. Field meanings are in bridge/PROTOCOL.md."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
F32_MAX = float(np.finfo(np.float32).max)
REJECT_KINDS = ("oversized", "malformed", "unknown_version", "id_mismatch", "non_finite", "bad_shape")
DRIVERS = ("expert", "policy", "fallback", "takeover")
MAX_CAMERA_NAMES = 64
MAX_EPISODE_STEPS = 10_000_000


class WireError(Exception):
    """A message that must be rejected; `kind` is one of `REJECT_KINDS` (one counter each)."""

    def __init__(self, kind: str, message: str) -> None:
        assert kind in REJECT_KINDS, kind
        super().__init__(message)
        self.kind = kind
        self.message = message

    def __str__(self) -> str:
        return f"{self.kind.replace('_', ' ')}: {self.message}"


@dataclass
class ResetRequest:
    """A validated `reset` command (from `codec.decode_control_request`); None: the node's default."""

    seed: int
    theme: str | None = None
    driver: Any = None  # "expert" | "policy" | {"mixed": {"beta": float}}
    speed: float | None = None
    max_steps: int | None = None
    noise_seed: int | None = None
    cameras: list[str] | None = None  # render only these; the others' images are empty


def camera_info(name: str, position: Sequence[float], yaw: float, pitch: float, roll: float,
                hfov_deg: float, label_correction: Sequence[float]) -> dict:
    """A `CameraInfo` map with plain Python floats (numpy scalars do not encode as CBOR)."""
    return {"name": name, "pose": {"position": [float(p) for p in position], "yaw": float(yaw),
                                   "pitch": float(pitch), "roll": float(roll)},
            "hfov_deg": float(hfov_deg), "label_correction": [float(c) for c in label_correction]}
