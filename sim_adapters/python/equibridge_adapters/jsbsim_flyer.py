"""JSBSim flyer (family flying): a Cessna 172 (JSBSim's bundled c172x) following a seeded, gentle
3-D trail with its own autopilot (heading hold and altitude hold), five synthesized cameras.

Actions: [δyaw, δz] per step. δyaw (rad, clockwise +) moves the autopilot's heading setpoint
(`ap/heading_setpoint`, degrees true), δz (m, downward +) lowers its altitude setpoint
(`ap/altitude_setpoint`, ft above ground). The setpoints integrate the actions but are kept within
a window around the aircraft's actual heading and altitude (anti-windup), so that a command the
aircraft cannot follow does not pile up.

Choices for an aircraft at c172 speeds (documented in README.md):
- the aircraft flies low (trail 35–50 m above flat ground) at about 40 m/s, so that nearby gates
  and the ground texture show parallax between cameras 0.25–0.5 m apart;
- the trail is gentle (heading changes with curvature under 1/1500 m⁻¹, climb under 2 %), so
  the autopilot-driven expert stays well inside the protocol's 2.5 m off-course distance;
- the off-course rule is the protocol's: 3-D distance to the trail > 2.5 m.
- reset speed is clamped to [30, 60] m/s (a c172 stalls below about 25 m/s); a throttle loop in
  the adapter holds it, since the c172x autopilot has no airspeed hold wired.

JSBSim has no renderer: each camera image is ray cast in numpy from the aircraft pose (ground
plane with a grid texture and the trail painted on it, gate frames along the trail, sky, fog).

Run: python -m equibridge_adapters.jsbsim_flyer --id jsbsim-0 [zenoh flags]
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
from collections.abc import Iterator, Sequence

import numpy as np

from .adapter import base_parser, run_adapter
from .extras import optional_import, require
from .geometry import Loop, wrap_angle
from .simulator import RigConfig, SimError, Simulator
from .wire import camera_info

DT = 0.1
JSB_HZ = 120
DEFAULT_SPEED = 40.0
MAX_DYAW = 0.03  # rad per step (0.3 rad/s, more than a c172 can turn)
MAX_DZ = 0.5  # m per step (5 m/s)
VERTICAL_OFFSET = 0.5
CAMERA_PITCH, HFOV_DEG = 0.2, 70.0  # pitched down more than the Rust rig: the trail is on the ground
OFF_COURSE_DISTANCE = 2.5
TRAIL_LENGTH = 3000.0
TAU_LAT, K_ALT = 8.0, 0.3  # expert: lateral closing time (s), altitude gain (m per m)
START_ALT = 42.0  # m above flat ground
TRAIL_HALF_WIDTH = 2.0  # m, painted on the ground
GATE_SPACING, GATE_HALF, GATE_BAR = 150.0, 4.0, 0.4
THEMES = ["park", "field"]
FT = 0.3048
LAT0, LON0 = 47.0, 8.0
EARTH_R = 6378137.0
PALETTES = {
    "park": {"g1": (70, 130, 60), "g2": (85, 150, 70), "line": (60, 100, 50), "trail": (200, 190, 150),
             "sky_top": (90, 140, 220), "sky_low": (200, 220, 240), "gate": (230, 110, 30)},
    "field": {"g1": (170, 150, 90), "g2": (190, 170, 100), "line": (140, 120, 70), "trail": (90, 70, 50),
              "sky_top": (120, 150, 200), "sky_low": (230, 230, 225), "gate": (40, 90, 200)},
}


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """JSBSim's C++ constructor prints a banner straight to file descriptor 1; the adapter's
    stdout must stay clean for whoever runs it, so fd 1 points at /dev/null meanwhile."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


with _quiet_stdout():
    jsbsim = optional_import("jsbsim", "jsbsim")



def heading_offset(lat: float, speed: float) -> float:
    """The expert's course offset (rad, clockwise +) for an aircraft `lat` m right of the trail:
    the course that closes the lateral error with time constant TAU_LAT (right → turn left)."""
    return math.asin(float(np.clip(-lat / TAU_LAT / max(speed, 1.0), -0.5, 0.5)))


def altitude_offset(above: float) -> float:
    """The expert's altitude setpoint offset (m) for an aircraft `above` m over the trail."""
    return -float(np.clip(K_ALT * above, -10.0, 10.0))


def camera_correction(y: float, z: float, labels: str) -> list[float]:
    """Label correction ⟨δyaw, δz⟩ of a camera at (`y` m left, `z` m up): with "expert", the change
    of the expert's command for an aircraft standing there, steady on the trail at the default
    speed (its setpoints on the schedule, so the command is the setpoint offsets, clipped)."""
    if labels == "paper":
        sign = lambda v: math.copysign(1.0, v) if v else 0.0  # noqa: E731
        return [0.03 * sign(y), 0.5 * sign(z)]
    return [float(np.clip(heading_offset(-y, DEFAULT_SPEED), -MAX_DYAW, MAX_DYAW)),
            float(np.clip(-altitude_offset(z), -MAX_DZ, MAX_DZ))]

class Trail:
    """A 3-D reference path (world x, y and altitude above ground sampled along arclength `s`)
    with gates every GATE_SPACING metres and a painted ground mask for rendering."""

    def __init__(self, xy: np.ndarray, alt: np.ndarray, hdg_sched: np.ndarray, alt_sched: np.ndarray) -> None:
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        self.s, self.xy, self.alt = s, xy, alt
        self.hdg_sched, self.alt_sched = hdg_sched, alt_sched  # autopilot setpoints (deg, ft) along s
        d = np.diff(xy, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        self.heading = np.unwrap(np.concatenate([h, h[-1:]]))
        self.line = Loop(xy)
        self.gates = [int(np.searchsorted(s, g)) for g in np.arange(GATE_SPACING, s[-1] - 50, GATE_SPACING)]
        # Painted trail mask on a 0.5 m raster covering the route.
        self.res = 0.5
        lo = xy.min(axis=0) - 50
        hi = xy.max(axis=0) + 50
        self.mask_origin = lo
        shape = (int((hi[1] - lo[1]) / self.res) + 1, int((hi[0] - lo[0]) / self.res) + 1)
        mask = np.zeros(shape, dtype=bool)
        ss = np.arange(0, s[-1], self.res / 2)
        px = np.interp(ss, s, xy[:, 0])
        py = np.interp(ss, s, xy[:, 1])
        rr = int(math.ceil(TRAIL_HALF_WIDTH / self.res))
        for dy in range(-rr, rr + 1):
            for dx in range(-rr, rr + 1):
                if (dx * dx + dy * dy) * self.res**2 <= TRAIL_HALF_WIDTH**2:
                    iy = ((py - lo[1]) / self.res).astype(int) + dy
                    ix = ((px - lo[0]) / self.res).astype(int) + dx
                    mask[iy, ix] = True
        self.mask = mask

    def schedule_at(self, s: float) -> tuple[float, float]:
        """The reference flight's autopilot setpoints where it was at arclength `s`."""
        i = int(round(float(np.interp(s, self.s, np.arange(len(self.s))))))
        return float(self.hdg_sched[i]), float(self.alt_sched[i])

    def alt_at(self, s: float) -> float:
        return float(np.interp(s, self.s, self.alt))

    def heading_at(self, s: float) -> float:
        return float(np.interp(s, self.s, self.heading))

    def point_at(self, s: float) -> np.ndarray:
        return np.array([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])])

    def project(self, p: np.ndarray, near_s: float | None = None) -> tuple[float, float]:
        """(along-track s, signed lateral + = right). A window around the last `s` keeps the
        projection on the right part of the trail and cheap."""
        if near_s is None:
            pr = self.line.project(p)
            return pr.s, pr.lateral
        i0 = max(int(np.searchsorted(self.s, near_s - 60)) - 1, 0)
        i1 = min(int(np.searchsorted(self.s, near_s + 120)) + 1, len(self.s) - 1)
        a = self.xy[i0:i1]
        seg = self.xy[i0 + 1:i1 + 1] - a
        L2 = np.maximum(np.sum(seg**2, axis=1), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", p[None, :2] - a, seg) / L2, 0, 1)
        near = a + t[:, None] * seg
        k = int(np.argmin(np.sum((p[None, :2] - near) ** 2, axis=1)))
        h = math.atan2(seg[k, 1], seg[k, 0])
        d = p[:2] - near[k]
        lateral_left = -math.sin(h) * d[0] + math.cos(h) * d[1]
        return float(self.s[i0 + k] + t[k] * math.sqrt(L2[k])), float(-lateral_left)


def _rot_body_to_world(phi: float, theta: float, psi: float) -> np.ndarray:
    """Body FLU (x forward, y left, z up) → world ENU, from JSBSim's NED Euler angles."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    rz = np.array([[cps, -sps, 0], [sps, cps, 0], [0, 0, 1]])
    ry = np.array([[cth, 0, sth], [0, 1, 0], [-sth, 0, cth]])
    rx = np.array([[1, 0, 0], [0, cph, -sph], [0, sph, cph]])
    r_ned_frd = rz @ ry @ rx
    t_frd_flu = np.diag([1.0, -1.0, -1.0])
    t_enu_ned = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    return t_enu_ned @ r_ned_frd @ t_frd_flu


class JsbsimFlyer(Simulator):
    """c172x under autopilot; expert = heading/altitude setpoints towards the trail ahead."""

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        self.fdm = self._new_fdm()
        self._trails: dict[int, Trail] = {}
        self.theme = THEMES[0]
        self.speed = DEFAULT_SPEED
        self._rays: tuple | None = None
        self.reset(0, THEMES[0], DEFAULT_SPEED, 0)

    @staticmethod
    def _new_fdm() -> jsbsim.FGFDMExec:
        """A fresh JSBSim instance: run_ic alone leaves autopilot integrators, filters and engine
        state from the previous flight, and the expert's exact replay of the reference flight
        needs bit-identical starts (about 30 ms)."""
        with _quiet_stdout():
            fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
            fdm.set_debug_level(0)
            if not fdm.load_model("c172x"):
                raise RuntimeError("JSBSim could not load c172x")
        fdm.set_dt(1.0 / JSB_HZ)
        return fdm

    # --- pose -------------------------------------------------------------------------------

    def _pos(self) -> np.ndarray:
        f = self.fdm
        lat, lon = f["position/lat-geod-deg"], f["position/long-gc-deg"]
        x = math.radians(lon - LON0) * EARTH_R * math.cos(math.radians(LAT0))
        y = math.radians(lat - LAT0) * EARTH_R
        return np.array([x + self.origin[0], y + self.origin[1], f["position/h-agl-ft"] * FT])

    def _update(self, first: bool = False) -> None:
        self.p = self._pos()
        prev = self.lat if not first else None
        self.s, self.lat = self.trail.project(self.p, self.s)
        self.lat_rate = 0.0 if prev is None else (self.lat - prev) / DT
        self.dz = self.p[2] - self.trail.alt_at(self.s)  # + = above the trail

    # --- Simulator --------------------------------------------------------------------------

    def family(self) -> str:
        return "flying"

    def name(self) -> str:
        return "jsbsim-c172x"

    def themes(self) -> list[str]:
        return list(THEMES)

    def cameras(self) -> list[dict]:
        d, v = self.rig.camera_offset, VERTICAL_OFFSET
        rows = [("left", [0.0, d, 0.0]), ("center", [0.0, 0.0, 0.0]), ("right", [0.0, -d, 0.0]),
                ("top", [0.0, 0.0, v]), ("bottom", [0.0, 0.0, -v])]
        return [camera_info(n, pos, 0.0, CAMERA_PITCH, 0.0, HFOV_DEG,
                            camera_correction(pos[1], pos[2], self.rig.labels)) for n, pos in rows]

    def image_spec(self) -> dict:
        return {"width": self.rig.width, "height": self.rig.height, "encoding": "rgb8"}

    def actions(self) -> list[dict]:
        return [{"name": "dyaw", "unit": "rad", "min": -MAX_DYAW, "max": MAX_DYAW},
                {"name": "dz", "unit": "m", "min": -MAX_DZ, "max": MAX_DZ}]

    def dt(self) -> float:
        return DT

    def configure_rig(self, rig: RigConfig) -> None:
        if not (8 <= rig.width <= 1024 and 8 <= rig.height <= 1024):
            raise SimError(f"invalid setting width/height: {rig.width}x{rig.height}")
        if rig != self.rig:
            self._rays = None
        self.rig = rig

    def reset(self, seed: int, theme: str, speed: float, noise_seed: int) -> None:
        if theme not in THEMES:
            raise SimError(f"unknown theme {theme!r} (expected one of {THEMES})")
        self.theme = theme
        self.speed = float(min(max(speed, 30.0), 60.0))
        key = (int(seed), round(self.speed, 3))
        if key not in self._trails:
            if len(self._trails) > 8:
                self._trails.clear()
            self._trails[key] = self._fly_reference(int(seed))
        self.trail = self._trails[key]
        self._init_flight()
        self.s = 0.0
        self._update(first=True)

    def _init_flight(self) -> None:
        """Same initial conditions for the reference flight and every episode: JSBSim is
        deterministic, so the expert replaying the reference schedule flies the trail exactly."""
        self.fdm = f = self._new_fdm()
        self.origin = np.zeros(2)
        f["ic/lat-geod-deg"] = LAT0
        f["ic/long-gc-deg"] = LON0
        f["ic/terrain-elevation-ft"] = 0.0
        f["ic/h-agl-ft"] = START_ALT / FT
        f["ic/psi-true-deg"] = 0.0
        f["ic/theta-deg"] = 0.0
        f["ic/phi-deg"] = 0.0
        f["ic/u-fps"] = self.speed / FT
        f["ic/v-fps"] = 0.0
        f["ic/w-fps"] = 0.0
        with _quiet_stdout():
            if not f.run_ic():
                raise SimError("JSBSim initial conditions failed")
        f["propulsion/set-running"] = -1
        f["fcs/mixture-cmd-norm"] = 1.0
        f["fcs/throttle-cmd-norm"] = 0.6
        f["ap/heading_hold"] = 1
        f["ap/altitude_hold"] = 1
        f["ap/attitude_hold"] = 0
        self.hdg_sp = 0.0
        self.alt_sp = START_ALT / FT
        f["ap/heading_setpoint"] = self.hdg_sp
        f["ap/altitude_setpoint"] = self.alt_sp
        self._thr_i = 0.0

    def _fly_reference(self, seed: int) -> Trail:
        """The trail is the path the aircraft itself flies under a seeded, gentle schedule of
        autopilot setpoints (turn rates under about 3 deg/s, altitude swings of a few metres), so
        it is always flyable by a c172 and the expert can hold it far inside 2.5 m."""
        rng = np.random.default_rng([seed, 17])
        terms = [(rng.uniform(8, 18), rng.uniform(50, 100), rng.uniform(0, 2 * np.pi)) for _ in range(2)]
        a_alt, p_alt, ph_alt = rng.uniform(3, 7), rng.uniform(40, 80), rng.uniform(0, 2 * np.pi)
        self.origin = np.zeros(2)
        self._init_flight()
        xy, alt, hs, als = [], [], [], []
        s_total, last = 0.0, None
        k = 0
        while s_total < TRAIL_LENGTH + 400 and k < 20000:
            t = k * DT
            hdg = sum(a * (math.sin(2 * math.pi * t / per + ph) - math.sin(ph)) for a, per, ph in terms)
            alt_ft = (START_ALT + a_alt * (math.sin(2 * math.pi * t / p_alt + ph_alt) - math.sin(ph_alt))) / FT
            p = self._pos()
            xy.append(p[:2])
            alt.append(p[2])
            hs.append(hdg % 360.0)
            als.append(alt_ft)
            if last is not None:
                s_total += float(np.hypot(*(p[:2] - last)))
            last = p[:2]
            self._advance(*self._toward(hdg, alt_ft))
            k += 1
        return Trail(np.array(xy), np.array(alt), np.array(hs), np.array(als))

    def _toward(self, hdg_deg: float, alt_ft: float) -> tuple[float, float]:
        """The [δyaw, δz] that moves the current setpoints towards the given ones, clipped."""
        dyaw = math.radians((hdg_deg - self.hdg_sp + 180.0) % 360.0 - 180.0)
        dz = -(alt_ft - self.alt_sp) * FT
        return float(np.clip(dyaw, -MAX_DYAW, MAX_DYAW)), float(np.clip(dz, -MAX_DZ, MAX_DZ))

    def step(self, action: Sequence[float]) -> None:
        dyaw = float(action[0]) if len(action) > 0 else 0.0
        dz = float(action[1]) if len(action) > 1 else 0.0
        self._advance(dyaw, dz)
        self._update()

    def _advance(self, dyaw: float, dz: float) -> None:
        f = self.fdm
        psi = f["attitude/psi-deg"]
        # Integrate, then keep within a window of the actual heading/altitude (anti-windup).
        err = (self.hdg_sp + math.degrees(dyaw) - psi + 180.0) % 360.0 - 180.0
        self.hdg_sp = (psi + max(-25.0, min(25.0, err))) % 360.0
        alt_ft = f["position/h-agl-ft"]
        self.alt_sp = max(alt_ft - 30.0 / FT, min(alt_ft + 30.0 / FT, self.alt_sp - dz / FT))
        self.alt_sp = max(self.alt_sp, 10.0 / FT)
        f["ap/heading_setpoint"] = self.hdg_sp
        f["ap/altitude_setpoint"] = self.alt_sp
        # Hold airspeed with the throttle (PI), as the c172x autopilot does not.
        v = f["velocities/vt-fps"] * FT
        e = self.speed - v
        self._thr_i = max(-0.5, min(0.5, self._thr_i + 0.02 * e * DT))
        f["fcs/throttle-cmd-norm"] = max(0.0, min(1.0, 0.6 + 0.08 * e + self._thr_i))
        for _ in range(int(round(DT * JSB_HZ))):
            f.run()

    # --- rendering --------------------------------------------------------------------------

    def _camera_rays(self) -> list[np.ndarray]:
        """Per-camera ray directions in the body frame (H, W, 3), cached per rig."""
        if self._rays is None:
            h, w = self.rig.height, self.rig.width
            tx = math.tan(math.radians(HFOV_DEG) / 2)
            ty = tx * h / w
            u = (2 * (np.arange(w) + 0.5) / w - 1) * tx
            v = (1 - 2 * (np.arange(h) + 0.5) / h) * ty
            d = np.stack([np.ones((h, w)), -np.broadcast_to(u, (h, w)), np.broadcast_to(v[:, None], (h, w))], -1)
            c, s = math.cos(CAMERA_PITCH), math.sin(CAMERA_PITCH)
            ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # pitch nose-down about body y
            d = d @ ry.T
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            self._rays = d
        return self._rays

    def render(self) -> list[np.ndarray]:
        f = self.fdm
        rot = _rot_body_to_world(f["attitude/phi-rad"], f["attitude/theta-rad"], f["attitude/psi-rad"])
        rays = self._camera_rays() @ rot.T  # world directions (H, W, 3)
        pal = PALETTES[self.theme]
        out = []
        # Gates ahead (and just behind), as planes perpendicular to the trail.
        gates = []
        for gi in self.trail.gates:
            gs = self.trail.s[gi]
            if -20.0 < gs - self.s < 600.0:
                c = np.array([*self.trail.xy[gi], self.trail.alt[gi]])
                hd = self.trail.heading[gi]
                gates.append((c, np.array([math.cos(hd), math.sin(hd), 0.0]),
                              np.array([-math.sin(hd), math.cos(hd), 0.0])))
        sky_t = np.clip(rays[..., 2] * 4, 0, 1)[..., None]
        sky = (1 - sky_t) * np.array(pal["sky_low"], np.float32) + sky_t * np.array(pal["sky_top"], np.float32)
        for cam in self.cameras():
            o = self.p + rot @ np.array(cam["pose"]["position"])
            dz = rays[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(dz < -1e-4, -o[2] / dz, np.inf)
            hit = np.isfinite(t) & (t < 3000)
            gx = o[0] + t * rays[..., 0]
            gy = o[1] + t * rays[..., 1]
            img = sky.copy()
            # Ground: checker of 10 m cells with darker grid lines, the trail painted on top.
            gxs, gys = np.where(hit, gx, 0.0), np.where(hit, gy, 0.0)
            checker = ((np.floor(gxs / 10) + np.floor(gys / 10)) % 2).astype(bool)
            ground = np.where(checker[..., None], np.array(pal["g1"], np.float32), np.array(pal["g2"], np.float32))
            line = (np.abs((gxs + 0.25) % 10 - 0.25) < 0.25) | (np.abs((gys + 0.25) % 10 - 0.25) < 0.25)
            ground[line] = pal["line"]
            m = self.trail.mask
            ix = ((gxs - self.trail.mask_origin[0]) / self.trail.res).astype(np.int64)
            iy = ((gys - self.trail.mask_origin[1]) / self.trail.res).astype(np.int64)
            inside = hit & (ix >= 0) & (iy >= 0) & (ix < m.shape[1]) & (iy < m.shape[0])
            on_trail = np.zeros_like(hit)
            on_trail[inside] = m[iy[inside], ix[inside]]
            ground[on_trail] = pal["trail"]
            fog = np.clip(np.where(hit, t, 0.0) / 1500.0, 0, 1)[..., None] ** 1.2
            ground = (1 - fog) * ground + fog * np.array(pal["sky_low"], np.float32)
            img = np.where(hit[..., None], ground, img)
            depth = np.where(hit, t, np.inf)
            for c, n, r in gates:
                den = rays @ n
                with np.errstate(divide="ignore", invalid="ignore"):
                    tg = ((c - o) @ n) / den
                ok = (den > 1e-6) & (tg > 0) & (tg < depth)
                q = o + tg[..., None] * rays - c
                a = np.abs(q @ r)
                b = np.abs(q[..., 2])
                frame = ok & (np.maximum(a, b) < GATE_HALF + GATE_BAR) & (np.maximum(a, b) > GATE_HALF)
                img[frame] = pal["gate"]
                depth = np.where(frame, tg, depth)
            out.append(np.clip(img, 0, 255).astype(np.uint8))
        return out

    # --- expert and state -------------------------------------------------------------------

    def expert_action(self) -> list[float]:
        """Replays the reference flight's setpoints at the current along-track position, plus a
        correction towards the trail: a heading offset against the lateral error and an
        altitude offset against the vertical one."""
        v = max(self.fdm["velocities/vt-fps"] * FT, 1.0)
        hdg, alt_ft = self.trail.schedule_at(self.s)
        # Off the trail: command a course relative to the trail that closes the lateral error
        # with time constant TAU_LAT (lat + = right → turn left), minus the course error the
        # aircraft already has (seen as its lateral rate), which damps the slow heading loop.
        hdg += math.degrees(heading_offset(self.lat, v))
        hdg -= math.degrees(math.asin(float(np.clip(self.lat_rate / v, -0.5, 0.5))))
        alt_ft += altitude_offset(self.dz) / FT
        return list(self._toward(hdg, alt_ft))

    def state(self) -> dict:
        f = self.fdm
        return {"position": [float(x) for x in self.p],
                "yaw": wrap_angle(math.pi / 2 - f["attitude/psi-rad"]),
                "speed": float(f["velocities/vt-fps"] * FT),
                "cross_track_error": float(self.lat),
                "vertical_error": float(self.dz),
                "progress": float(np.clip(self.s / TRAIL_LENGTH, 0.0, 1.0))}

    def distance(self) -> float:
        return math.hypot(self.lat, self.dz)

    def off_course(self) -> bool:
        return self.distance() > OFF_COURSE_DISTANCE

    def finished(self) -> bool:
        return self.s >= TRAIL_LENGTH


def main(argv: Sequence[str] | None = None) -> int:
    require(jsbsim)
    p = base_parser("equibridge JSBSim c172x simulator (family flying)", width=200, height=66,
                    speed=DEFAULT_SPEED, camera_offset=0.25)

    def make(args: argparse.Namespace) -> JsbsimFlyer:
        return JsbsimFlyer(RigConfig(args.camera_offset, args.width, args.height, args.labels))

    return run_adapter(make, p, argv)


if __name__ == "__main__":
    sys.exit(main())
