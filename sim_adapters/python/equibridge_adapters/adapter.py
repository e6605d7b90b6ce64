"""The adapter loop (as Rust's `sim::adapter`): serves any `Simulator` over Zenoh, doing the IO
and asking `EpisodeCore` every decision; `run_adapter` is what each adapter's `main` calls.

Threading model: Zenoh delivers queries and samples on its own threads. `info` and `params`
queries are answered right there (they only read snapshots guarded by locks); `control` queries
and actions are handed to the single simulator thread through a bounded event queue, because
only that thread may touch the simulator (MuJoCo and pygame are not thread-safe).
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .codec import decode_action, decode_control_request, encode, error_reply
from .episode import LATE_IN_A_ROW_WARNING, EpisodeCore, sanitize_expert
from .keys import NODE_ID_RE, alive_key, sim_key
from .params import ParamStore, serve_params
from .rejects import Rejects
from .session import add_zenoh_args, open_session
from .simulator import RigConfig, SimError, Simulator
from .wire import SCHEMA_VERSION, ResetRequest, WireError

log = logging.getLogger("equibridge")


@dataclass
class AdapterConfig:
    """Settings of one served simulator; each also becomes a live parameter of the node."""

    id: str
    speed: float
    rig: RigConfig
    lockstep: bool = True
    action_deadline_ms: int = 1000
    takeover_s: float = 6.0
    max_steps: int = 600
    action_queue: int = 64


@dataclass
class AdapterStats:
    frames: int = 0
    episodes: int = 0
    late_actions: int = 0
    stale_actions: int = 0
    dropped_actions: int = 0
    interventions: int = 0
    rejects: Rejects = field(default_factory=Rejects)


@dataclass
class _Running:
    """A started episode: its decisions live in `core`; the rest is what only IO needs."""

    core: EpisodeCore
    wanted: list[bool] | None = None  # per camera: sent in this episode (None: all)
    route: dict | None = None  # {"seed", "theme"} of the reset, sent in every bundle

    @property
    def episode(self) -> int:
        return self.core.id


class Adapter:
    """Serves one `Simulator` over Zenoh as PROTOCOL.md describes."""

    def __init__(self, session: Any, prefix: str, sim: Simulator, cfg: AdapterConfig) -> None:
        if not NODE_ID_RE.match(cfg.id):
            raise ValueError(f"invalid node id {cfg.id!r} (expected [A-Za-z0-9_-]{{1,64}})")
        self.session = session
        self.prefix = prefix
        self.sim = sim
        self.cfg = cfg
        self.stats = AdapterStats()
        self.params = ParamStore()
        p = self.params
        p.register_float("speed", cfg.speed, 0.1, 60.0, "default forward speed, m/s (next reset)")
        p.register_float("camera_offset", cfg.rig.camera_offset, 0.0, 3.0,
                         "lateral offset of the side cameras, m (next reset)")
        p.register_int("width", cfg.rig.width, 8, 1024, "image width, px (next reset)")
        p.register_int("height", cfg.rig.height, 8, 1024, "image height, px (next reset)")
        p.register_int("action_deadline_ms", cfg.action_deadline_ms, 1, 600_000, "lockstep action deadline, ms")
        p.register_bool("lockstep", cfg.lockstep, "wait for each step's action (else run in real time)")
        p.register_int("max_steps", cfg.max_steps, 1, 10_000_000, "default episode length, steps")
        p.register_float("takeover_s", cfg.takeover_s, 0.0, 600.0,
                         "expert takeover after an intervention, simulated s")
        self._cond = threading.Condition()
        self._controls: collections.deque = collections.deque()
        self._actions: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._next_episode = 1
        self._info_lock = threading.Lock()
        self._sim_info: dict = {}
        self._n_actions = 0
        self._specs: list[dict] = []
        self._refresh_sim_info()

    # --- keys and info ----------------------------------------------------------------------

    def key(self, what: str) -> str:
        return sim_key(self.prefix, self.cfg.id, what)

    def _refresh_sim_info(self) -> None:
        """Snapshot of what the simulator declares; only the simulator thread calls this (at
        start-up and after a reset), so Zenoh threads never touch the simulator."""
        specs = [dict(a, min=float(a["min"]), max=float(a["max"])) for a in self.sim.actions()]
        snap = {"family": self.sim.family(), "simulator": self.sim.name(), "cameras": self.sim.cameras(),
                "image": self.sim.image_spec(), "actions": specs, "dt": float(self.sim.dt()),
                "themes": list(self.sim.themes())}
        with self._info_lock:
            self._sim_info = snap
        self._specs = specs
        self._n_actions = len(specs)

    def info(self) -> dict:
        with self._info_lock:
            s = self._sim_info
        p = self.params
        return {"version": SCHEMA_VERSION, "sim_id": self.cfg.id, "family": s["family"],
                "simulator": s["simulator"], "cameras": s["cameras"], "image": s["image"],
                "actions": s["actions"],
                "episode": {"dt": s["dt"], "max_steps": p.get("max_steps"), "lockstep": p.get("lockstep"),
                            "action_deadline_ms": p.get("action_deadline_ms"),
                            "takeover_s": p.get("takeover_s"), "themes": s["themes"]}}

    # --- Zenoh callbacks (Zenoh threads) ----------------------------------------------------

    def _on_info(self, query: Any) -> None:
        try:
            query.reply(self.key("info"), encode(self.info()))
        except Exception:
            log.exception("info reply failed")

    def stats_message(self) -> dict:
        """The `…/stats` reply: counters since start (kinds with no reject are absent)."""
        st = self.stats
        return {"version": SCHEMA_VERSION, "sim_id": self.cfg.id, "frames": st.frames,
                "episodes": st.episodes, "late_actions": st.late_actions,
                "stale_actions": st.stale_actions,
                "rejects": {k: n for k, n in st.rejects.summary().items() if n > 0}}

    def _on_stats(self, query: Any) -> None:
        try:
            query.reply(self.key("stats"), encode(self.stats_message()))
        except Exception:
            log.exception("stats reply failed")

    def _on_control(self, query: Any) -> None:
        with self._cond:
            self._controls.append(query)
            self._cond.notify()

    def _on_action(self, sample: Any) -> None:
        try:
            data = sample.payload.to_bytes()
            key = str(sample.key_expr)
        except Exception:
            log.exception("reading an action sample failed")
            return
        with self._cond:
            if len(self._actions) >= self.cfg.action_queue:
                self._actions.popleft()  # bounded: the oldest goes, and is counted
                self.stats.dropped_actions += 1
            self._actions.append((key, data))
            self._cond.notify()

    def stop(self) -> None:
        """Asks the loop to end (signal handlers call this)."""
        self._stop.set()
        with self._cond:
            self._cond.notify()

    # --- episodes ---------------------------------------------------------------------------

    def _start_episode(self, r: ResetRequest) -> _Running:
        """Validates a reset and starts the episode; raises SimError (→ bad_request)."""
        themes = self.sim.themes()
        theme = r.theme if r.theme is not None else (themes[0] if themes else "")
        if theme not in themes:
            raise SimError(f"unknown theme {theme!r} (expected one of {themes})")
        speed = r.speed if r.speed is not None else float(self.params.get("speed"))
        if not (math.isfinite(speed) and 0.0 < speed <= 60.0):
            raise SimError(f"speed must be in (0, 60] m/s, got {speed:g}")
        mode = r.driver if r.driver is not None else "expert"
        if isinstance(mode, dict):
            beta = float(mode["mixed"]["beta"])
            if not 0.0 <= beta <= 1.0:
                raise SimError(f"mixed beta must be in [0, 1], got {beta:g}")
            mode = ("mixed", beta)
        max_steps = r.max_steps if r.max_steps is not None else int(self.params.get("max_steps"))
        if max_steps < 1:
            raise SimError("max_steps must be at least 1")
        rig = RigConfig(camera_offset=float(self.params.get("camera_offset")),
                        width=int(self.params.get("width")), height=int(self.params.get("height")),
                        labels=self.cfg.rig.labels)
        self.sim.configure_rig(rig)
        wanted = None
        if r.cameras is not None:
            names = [c["name"] for c in self.sim.cameras()]
            if not r.cameras:
                raise SimError("cameras, when given, must name at least one")
            unknown = [c for c in r.cameras if c not in names]
            if unknown:
                raise SimError(f"no camera named {unknown[0]!r}; the rig has {names}")
            wanted = [n in r.cameras for n in names]
        noise_seed = r.noise_seed if r.noise_seed is not None else r.seed
        self.sim.reset(seed=r.seed, theme=theme, speed=speed, noise_seed=noise_seed)
        self._refresh_sim_info()
        ep = self._next_episode
        self._next_episode += 1
        self.stats.episodes += 1
        return _Running(EpisodeCore(ep, mode, max_steps, noise_seed), wanted=wanted,
                        route={"seed": r.seed, "theme": theme})

    def _handle_control(self, query: Any, current: int | None) -> _Running | str | None:
        """Answers one control query; returns a started episode, "stop", or None."""
        try:
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else b""
            try:
                req = decode_control_request(raw)
            except WireError as e:
                self.stats.rejects.record(self.key("control"), e)
                query.reply_err(error_reply("bad_request", f"control request rejected: {e}"))
                return None
            if req == "stop":
                query.reply(self.key("control"), encode({"version": SCHEMA_VERSION, "episode": current or 0}))
                return "stop"
            assert isinstance(req, ResetRequest)
            try:
                run = self._start_episode(req)
            except SimError as e:
                query.reply_err(error_reply("bad_request", str(e)))
                return None
            log.debug("episode %d started (seed %d)", run.episode, req.seed)
            query.reply(self.key("control"), encode({"version": SCHEMA_VERSION, "episode": run.episode}))
            return run
        except Exception as e:  # a simulator bug on reset must not kill the node
            log.exception("control query failed")
            try:
                query.reply_err(error_reply("bad_request", f"reset failed: {e}"))
            except Exception:
                log.exception("could not send the error reply")
            return None
        finally:
            query.drop()

    def _publish(self, publisher: Any, run: _Running, expert: list[float], done: bool) -> None:
        core = run.core
        images = self.sim.render()
        spec = self.sim.image_spec()
        h, w = int(spec["height"]), int(spec["width"])
        blobs = []
        for i, img in enumerate(images):
            if run.wanted is not None and not run.wanted[i]:
                # Rendered anyway (the Simulator interface renders the whole rig), not sent.
                blobs.append(b"")
                continue
            a = np.asarray(img)
            if a.shape != (h, w, 3) or a.dtype != np.uint8:
                log.error("camera %d rendered %s %s, expected (%d, %d, 3) uint8; sending black", i,
                          a.shape, a.dtype, h, w)
                a = np.zeros((h, w, 3), np.uint8)
            blobs.append(np.ascontiguousarray(a).tobytes())
        st = self.sim.state()
        state = {"position": [float(x) for x in st["position"]], "yaw": float(st["yaw"]),
                 "speed": float(st["speed"]), "cross_track_error": float(st["cross_track_error"]),
                 "vertical_error": float(st.get("vertical_error", 0.0)),
                 "progress": float(min(max(st["progress"], 0.0), 1.0)),
                 "intervening": core.intervening, "interventions": core.interventions}
        bundle = {"version": SCHEMA_VERSION, "sim_id": self.cfg.id, "episode": core.id, "step": core.step,
                  "sim_time": float(core.sim_time), "image": spec, "images": blobs,
                  "expert_action": [float(x) for x in expert], "applied_action": [float(x) for x in core.applied],
                  "driver": core.driver, "state": state, "done": done}
        if run.route is not None:
            bundle["route"] = run.route
        if core.step == 0 and not publisher.matching_status:
            # Routes to a subscriber that just appeared may still be forming; a lost step-0
            # bundle would stall a lockstep learner until the deadline.
            t_end = time.monotonic() + 0.5
            while not publisher.matching_status and time.monotonic() < t_end:
                time.sleep(0.005)
        # Counted before the put: a learner that has the frame and asks for the counters at once
        # must find it counted (as the Rust adapter does).
        self.stats.frames += 1
        try:
            publisher.put(encode(bundle))
        except Exception as e:
            self.stats.frames -= 1
            log.warning("frame publish failed: %s", e)

    def _note_unexpected(self, key: str, data: bytes) -> None:
        try:
            decode_action(data, self.cfg.id, self._n_actions)
            self.stats.stale_actions += 1
        except WireError as e:
            self.stats.rejects.record(key, e)

    def _next_event(self, timeout: float | None) -> tuple[str, Any] | None:
        with self._cond:
            end = None if timeout is None else time.monotonic() + timeout
            while not (self._controls or self._actions or self._stop.is_set()):
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining if remaining is not None else 0.5)
            if self._stop.is_set():
                return ("stop", None)
            if self._controls:
                return ("control", self._controls.popleft())
            return ("action", self._actions.popleft())

    def run(self) -> None:
        """Declares everything (liveliness token last) and serves until `stop()`."""
        import zenoh

        s = self.session
        info_q = s.declare_queryable(self.key("info"), self._on_info)
        control_q = s.declare_queryable(self.key("control"), self._on_control)
        stats_q = s.declare_queryable(self.key("stats"), self._on_stats)
        action_sub = s.declare_subscriber(self.key("action"), self._on_action)
        frames = s.declare_publisher(self.key("frames"), congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.DATA)
        params_q = serve_params(s, self.prefix, self.cfg.id, self.params)
        # The token comes last, so whoever sees it can already query everything above.
        token = s.liveliness().declare_token(alive_key(self.prefix, "sim", self.cfg.id))
        log.info("simulator ready: id=%s family=%s simulator=%s", self.cfg.id, self.sim.family(), self.sim.name())
        print(f"equibridge: simulator {self.cfg.id} ready", file=sys.stderr, flush=True)
        try:
            self._loop(frames)
        finally:
            for d in (token, params_q, frames, action_sub, stats_q, control_q, info_q):
                try:
                    d.undeclare()
                except Exception as e:
                    log.debug("undeclare failed: %s", e)
            log.info("simulator stopped: frames=%d late=%d stale=%d rejects=%s interventions=%d",
                     self.stats.frames, self.stats.late_actions, self.stats.stale_actions,
                     self.stats.rejects.summary(), self.stats.interventions)

    def _loop(self, frames: Any) -> None:
        running: _Running | None = None
        pending_expert: list[float] = []
        while not self._stop.is_set():
            if running is None:
                ev = self._next_event(None)
                if ev is None or ev[0] == "stop":
                    continue
                if ev[0] == "control":
                    r = self._handle_control(ev[1], None)
                    if isinstance(r, _Running):
                        pending_expert = self._expert()
                        self._publish(frames, r, pending_expert, False)
                        running = r
                else:
                    self._note_unexpected(*ev[1])
                continue

            run = running
            running = None
            lockstep = bool(self.params.get("lockstep"))
            wait = int(self.params.get("action_deadline_ms")) / 1000.0 if lockstep else float(self.sim.dt())
            deadline = time.monotonic() + wait
            got: list[float] | None = None
            control: _Running | str | None = None
            while True:
                ev = self._next_event(max(0.0, deadline - time.monotonic()))
                if ev is None:
                    break
                if ev[0] == "stop":
                    return
                if ev[0] == "control":
                    control = self._handle_control(ev[1], run.episode)
                    if control is not None:
                        break
                    continue
                key, data = ev[1]
                try:
                    act = decode_action(data, self.cfg.id, self._n_actions)
                except WireError as e:
                    self.stats.rejects.record(key, e)
                    continue
                if act["episode"] == run.episode and act["step"] == run.core.step:
                    got = act["values"]
                    if lockstep:
                        break
                else:
                    self.stats.stale_actions += 1
            if control == "stop":
                continue
            if isinstance(control, _Running):
                pending_expert = self._expert()
                self._publish(frames, control, pending_expert, False)
                running = control
                continue
            core = run.core
            timeliness = core.note_action(lockstep, got is not None)
            if timeliness != "on_time":
                self.stats.late_actions += 1
            if timeliness == "warn":
                # Zenoh reports a match even when access control drops every message.
                log.warning("no action for %d steps in a row of episode %d (the expert drives): is a "
                            "learner there, and does access control let its actions reach this "
                            "simulator?", LATE_IN_A_ROW_WARNING, core.id)

            expert = pending_expert
            action, driver = core.choose(expert, got, self._specs)
            try:
                self.sim.step(action)
            except Exception:
                log.exception("simulator step failed; ending the episode")
                self._publish(frames, run, expert, core.step_failed().done)
                continue
            outcome = core.stepped(action, driver, float(self.sim.dt()), bool(self.sim.off_course()),
                                   bool(self.sim.finished()), float(self.params.get("takeover_s")))
            if outcome.intervened:
                # Leaving the course hands control to the expert for takeover_s.
                self.stats.interventions += 1
                log.debug("intervention: episode %d step %d", core.id, core.step)
            pending_expert = self._expert()
            self._publish(frames, run, pending_expert, outcome.done)
            if not outcome.done:
                running = run

    def _expert(self) -> list[float]:
        """The expert's action, clamped and finite (a NaN from a simulator must not go out)."""
        return sanitize_expert([float(v) for v in self.sim.expert_action()], self._specs)


def base_parser(description: str, *, width: int, height: int, speed: float, camera_offset: float,
                max_steps: int = 600) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--id", required=True, help="simulator id, [A-Za-z0-9_-]{1,64}")
    p.add_argument("--width", type=int, default=width, help=f"image width, px (default {width})")
    p.add_argument("--height", type=int, default=height, help=f"image height, px (default {height})")
    p.add_argument("--camera-offset", type=float, default=camera_offset,
                   help=f"lateral offset of the side cameras, m (default {camera_offset})")
    p.add_argument("--labels", choices=["expert", "paper"], default="expert",
                   help="label corrections: the expert's response to each camera's displacement, or the "
                        "paper's constants")
    p.add_argument("--speed", type=float, default=speed, help=f"default forward speed, m/s (default {speed})")
    p.add_argument("--max-steps", type=int, default=max_steps, help=f"default episode length (default {max_steps})")
    p.add_argument("--action-deadline-ms", type=int, default=1000, help="lockstep action deadline (default 1000)")
    p.add_argument("--takeover-s", type=float, default=6.0, help="expert takeover, simulated s (default 6)")
    p.add_argument("--free-running", action="store_true", help="advance every dt of wall-clock time")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    add_zenoh_args(p)
    return p


def run_adapter(make_sim: Callable[[argparse.Namespace], Simulator], parser: argparse.ArgumentParser,
                argv: Sequence[str] | None = None) -> int:
    """Parses flags, builds the simulator, opens the session and serves until SIGINT/SIGTERM."""
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not NODE_ID_RE.match(args.id):
        parser.error(f"--id {args.id!r}: expected [A-Za-z0-9_-]{{1,64}}")
    if not (8 <= args.width <= 1024 and 8 <= args.height <= 1024):
        parser.error("--width and --height must be in [8, 1024]")
    sim = make_sim(args)
    try:
        session = open_session(args)
    except ValueError as e:
        parser.error(str(e))
    cfg = AdapterConfig(id=args.id, speed=args.speed,
                        rig=RigConfig(camera_offset=args.camera_offset, width=args.width, height=args.height,
                                      labels=args.labels),
                        lockstep=not args.free_running, action_deadline_ms=args.action_deadline_ms,
                        takeover_s=args.takeover_s, max_steps=args.max_steps)
    adapter = Adapter(session, args.prefix, sim, cfg)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: adapter.stop())
    try:
        adapter.run()
    finally:
        sim.close()
        session.close()
    return 0
