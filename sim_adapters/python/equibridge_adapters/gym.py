"""`BridgeEnv`: a Gymnasium environment driving ANY simulator on the equibridge bridge.

It discovers a simulator (or takes `sim_id`), reads its `SimInfo`, resets episodes through the
`control` queryable in `policy` mode and steps by publishing the action for each step and waiting
for the next lockstep frame bundle. The simulator may be a Python adapter or a Rust built-in;
nothing here knows which.

Observation: the camera images, `Box(0, 255, (n_cams, H, W, 3), uint8)` (or a `Dict` keyed by
camera name with `observation="dict"`). Action: `Box` from the `ActionSpec`s. Reward:
-|cross-track error| (metres). `terminated`: an intervention started (the simulator says the
vehicle left the course). `truncated`: the episode's last bundle (`done`: max_steps or route
complete). `info` carries the bundle's state, expert action and driver.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from .client import SimClient, discover
from .extras import MissingExtra
from .keys import DEFAULT_PREFIX
from .session import add_zenoh_args, open_session

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as e:  # BridgeEnv subclasses gymnasium.Env, so this module needs it now
    raise MissingExtra("gym", e) from None


class BridgeEnv(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, sim_id: str | None = None, *, prefix: str = DEFAULT_PREFIX, session: Any = None,
                 zenoh_args: list[str] | None = None, theme: str | None = None, max_steps: int | None = None,
                 speed: float | None = None, observation: str = "box", step_timeout: float = 30.0,
                 render_mode: str | None = None) -> None:
        """`session`: an open Zenoh session to reuse; otherwise one is opened from `zenoh_args`
        (the same flags as every equibridge node, e.g. ["-e", "tcp/127.0.0.1:7447"])."""
        if observation not in ("box", "dict"):
            raise ValueError(f"observation must be 'box' or 'dict', got {observation!r}")
        self._own_session = session is None
        if session is None:
            p = argparse.ArgumentParser(add_help=False)
            add_zenoh_args(p)
            args = p.parse_args(zenoh_args or [])
            prefix = args.prefix if zenoh_args and "--prefix" in zenoh_args else prefix
            session = open_session(args)
        self.session = session
        if sim_id is None:
            ids = discover(session, prefix)
            if not ids:
                raise RuntimeError(f"no simulator alive under {prefix}/alive/sim/*")
            sim_id = ids[0]
        self.client = SimClient(session, prefix, sim_id)
        info = self.client.info
        self.sim_info = info
        self.camera_names = [c["name"] for c in info["cameras"]]
        self.h, self.w = int(info["image"]["height"]), int(info["image"]["width"])
        if info["image"]["encoding"] != "rgb8":
            raise ValueError(f"BridgeEnv needs rgb8 images, {sim_id} sends {info['image']['encoding']}")
        n = len(self.camera_names)
        if observation == "box":
            self.observation_space = spaces.Box(0, 255, (n, self.h, self.w, 3), np.uint8)
        else:
            self.observation_space = spaces.Dict(
                {c: spaces.Box(0, 255, (self.h, self.w, 3), np.uint8) for c in self.camera_names})
        lo = np.array([a["min"] for a in info["actions"]], np.float32)
        hi = np.array([a["max"] for a in info["actions"]], np.float32)
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        self._obs_kind = observation
        self.theme, self.max_steps, self.speed = theme, max_steps, speed
        self.step_timeout = step_timeout
        self.render_mode = render_mode
        self._episode: int | None = None
        self._step = 0
        self._interventions = 0
        self._last: dict | None = None

    @property
    def episode(self) -> int | None:
        """The simulator's id of the running episode."""
        return self._episode

    def _obs(self, bundle: dict) -> Any:
        imgs = [np.frombuffer(b, np.uint8).reshape(self.h, self.w, 3) for b in bundle["images"]]
        if self._obs_kind == "box":
            return np.stack(imgs)
        return {c: img.copy() for c, img in zip(self.camera_names, imgs, strict=True)}

    @staticmethod
    def _info(bundle: dict) -> dict:
        return {"state": bundle["state"], "expert_action": np.asarray(bundle["expert_action"], np.float32),
                "applied_action": np.asarray(bundle["applied_action"], np.float32), "driver": bundle["driver"],
                "step": bundle["step"], "sim_time": bundle["sim_time"]}  # the episode id is `self.episode`:
        # it differs between identical resets, and check_env wants identical infos

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        """`options` may carry `route_seed`, `theme`, `max_steps`, `speed`, `noise_seed`; without
        `route_seed` the route comes from the env's seeded generator, so `reset(seed=s)` is
        reproducible."""
        super().reset(seed=seed)
        o = dict(options or {})
        route = int(o.pop("route_seed", self.np_random.integers(0, 2**31 - 1)))
        kw = {"theme": o.pop("theme", self.theme), "max_steps": o.pop("max_steps", self.max_steps),
              "speed": o.pop("speed", self.speed), "noise_seed": o.pop("noise_seed", None)}
        if o:
            raise ValueError(f"unknown reset options {sorted(o)}")
        self._episode = self.client.reset(route, driver="policy", **kw)
        self._step = 0
        self._interventions = 0
        b = self.client.next_frame(self._episode, 0, timeout=self.step_timeout)
        self._last = b
        return self._obs(b), self._info(b)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, np.float64).reshape(-1), self.action_space.low, self.action_space.high)
        if a.shape != self.action_space.shape or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite with shape {self.action_space.shape}, got {action!r}")
        self.client.send_action(self._episode, self._step, a.tolist())
        self._step += 1
        b = self.client.next_frame(self._episode, self._step, timeout=self.step_timeout)
        self._last = b
        st = b["state"]
        terminated = bool(st["interventions"] > self._interventions)
        self._interventions = st["interventions"]
        truncated = bool(b["done"]) and not terminated
        reward = -abs(float(st["cross_track_error"]))
        return self._obs(b), reward, terminated, truncated, self._info(b)

    def render(self) -> np.ndarray | None:
        """The current frame's cameras side by side (rgb_array)."""
        if self._last is None:
            return None
        imgs = [np.frombuffer(b, np.uint8).reshape(self.h, self.w, 3) for b in self._last["images"]]
        return np.concatenate(imgs, axis=1)

    def close(self) -> None:
        try:
            if self._episode is not None:
                self.client.stop()
        except Exception as e:  # the simulator may be gone already; closing must still work
            gymnasium.logger.warn(f"BridgeEnv: stop failed: {e}")
        self.client.close()
        if self._own_session:
            self.session.close()
        self._episode = None
