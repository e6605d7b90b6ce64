"""Seeded closed-loop routes and projection onto them, shared by the Python simulators.

A route is a closed polyline in the world x/y plane (x east, y north), travelled counter-clockwise.
`Loop.project` gives the arclength of the nearest point and the signed lateral offset with the
protocol's sign (+ = vehicle to the RIGHT of the path), so every adapter measures cross-track
error the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Projection:
    s: float  # arclength of the nearest point, [0, length)
    lateral: float  # signed distance, + = right of the path
    heading: float  # path heading at the nearest point (CCW from +x)
    point: np.ndarray  # nearest point on the path


class Loop:
    """A closed polyline with arclength lookups."""

    def __init__(self, pts: np.ndarray) -> None:
        self.pts = np.asarray(pts, dtype=np.float64)
        self.nxt = np.roll(self.pts, -1, axis=0)
        self.seg = self.nxt - self.pts
        self.seg_len = np.linalg.norm(self.seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.cum[-1])
        self.heading_seg = np.arctan2(self.seg[:, 1], self.seg[:, 0])

    def point_at(self, s: float) -> np.ndarray:
        s = s % self.length
        i = int(np.searchsorted(self.cum, s, side="right") - 1)
        i = min(max(i, 0), len(self.pts) - 1)
        t = (s - self.cum[i]) / max(self.seg_len[i], 1e-9)
        return self.pts[i] + t * self.seg[i]

    def heading_at(self, s: float) -> float:
        s = s % self.length
        i = int(np.searchsorted(self.cum, s, side="right") - 1)
        return float(self.heading_seg[min(max(i, 0), len(self.pts) - 1)])

    def curvature_at(self, s: float, ds: float = 2.0) -> float:
        """Signed curvature (1/m, + = turning left), by finite differences of the heading."""
        d = self.heading_at(s + ds) - self.heading_at(s - ds)
        d = (d + np.pi) % (2 * np.pi) - np.pi
        return float(d / (2 * ds))

    def project(self, p: np.ndarray) -> Projection:
        p = np.asarray(p[:2], dtype=np.float64)
        rel = p - self.pts
        t = np.clip(np.einsum("ij,ij->i", rel, self.seg) / np.maximum(self.seg_len**2, 1e-12), 0.0, 1.0)
        near = self.pts + t[:, None] * self.seg
        d2 = np.sum((p - near) ** 2, axis=1)
        i = int(np.argmin(d2))
        q = near[i]
        h = float(self.heading_seg[i])
        left = np.array([-np.sin(h), np.cos(h)])
        lateral_left = float(np.dot(p - q, left))
        return Projection(s=float(self.cum[i] + t[i] * self.seg_len[i]), lateral=-lateral_left, heading=h, point=q)

    def offset(self, right: float) -> Loop:
        """The loop shifted `right` metres to the right of the direction of travel."""
        tangent = self.nxt - np.roll(self.pts, 1, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        right_n = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
        return Loop(self.pts + right * right_n)

    def normals_right(self) -> np.ndarray:
        tangent = self.nxt - np.roll(self.pts, 1, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        return np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)


def seeded_loop(seed: int, radius: float = 70.0, n: int = 720, wiggle: float = 0.12) -> Loop:
    """A closed, non-self-intersecting road from a seeded curvature function: a polar curve
    r(θ) = R (1 + Σ a_k cos(kθ + φ_k)) with small harmonics (k = 2..4), so the radius of
    curvature stays well above a car's turning radius and the curve never crosses itself."""
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = np.ones_like(theta)
    for k in (2, 3, 4):
        a = rng.uniform(0.3, 1.0) * wiggle / k
        r += a * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
    r *= radius * rng.uniform(0.85, 1.15)
    return Loop(np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1))


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)
