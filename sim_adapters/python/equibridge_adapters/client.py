"""A learner-side client for one simulator on the bridge: info, control, actions, frames, params.

Used by `gym.BridgeEnv`, the tests and `bench.py`. Frames are validated with the same decoder a
Rust learner uses and queued (bounded, oldest dropped) so a slow consumer never grows memory.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import zenoh

from .codec import _decode_versioned, decode_frame_bundle, encode
from .keys import alive_key, param_key, sim_key
from .wire import SCHEMA_VERSION, WireError


class QueryError(Exception):
    """An ErrorReply (or Zenoh's own Timeout) from a queryable."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def _decode_error(payload: bytes) -> QueryError:
    try:
        m = _decode_versioned(payload)
        return QueryError(str(m.get("code")), str(m.get("message")))
    except WireError:
        return QueryError("zenoh", payload.decode("utf-8", "replace"))


def query_all(session: zenoh.Session, selector: str, payload: bytes | None = None,
              timeout: float = 5.0) -> list[tuple[str, bytes | QueryError]]:
    """Every reply of a query: (key, payload) or (key or "", QueryError)."""
    out: list[tuple[str, bytes | QueryError]] = []
    replies = session.get(selector, payload=payload, timeout=timeout,
                          congestion_control=zenoh.CongestionControl.BLOCK,
                          priority=zenoh.Priority.INTERACTIVE_HIGH)
    for r in replies:
        if r.ok is not None:
            out.append((str(r.ok.key_expr), r.ok.payload.to_bytes()))
        else:
            out.append(("", _decode_error(r.err.payload.to_bytes())))
    return out


def query_one(session: zenoh.Session, selector: str, payload: bytes | None = None,
              timeout: float = 5.0) -> dict:
    """The single expected reply, decoded; raises QueryError for an error reply or no reply."""
    replies = query_all(session, selector, payload, timeout)
    if not replies:
        raise QueryError("no_reply", f"no reply on {selector}")
    _, p = replies[0]
    if isinstance(p, QueryError):
        raise p
    return _decode_versioned(p)


def discover(session: zenoh.Session, prefix: str, timeout: float = 5.0) -> list[str]:
    """Ids of simulators alive now (their liveliness tokens)."""
    end = time.monotonic() + timeout
    while True:
        ids = sorted({str(r.ok.key_expr).rsplit("/", 1)[-1]
                      for r in session.liveliness().get(alive_key(prefix, "sim", "*"), timeout=1.0) if r.ok})
        if ids or time.monotonic() > end:
            return ids
        time.sleep(0.1)


class SimClient:
    """Drives one simulator: subscribe to its frames, publish actions (BLOCK, InteractiveHigh)."""

    def __init__(self, session: zenoh.Session, prefix: str, sim_id: str, queue: int = 256) -> None:
        self.session = session
        self.prefix = prefix
        self.sim_id = sim_id
        self._frames: collections.deque = collections.deque(maxlen=queue)
        self._cond = threading.Condition()
        self.rejected = 0
        self.n_cameras: int | None = None
        self._sub = session.declare_subscriber(self._key("frames"), self._on_frame)
        self._pub = session.declare_publisher(self._key("action"),
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              priority=zenoh.Priority.INTERACTIVE_HIGH)
        self.info = self.fetch_info()
        self.n_cameras = len(self.info["cameras"])
        # Wait for the simulator's subscriber, or the first actions are lost while routes form.
        end = time.monotonic() + 3.0
        while not self._pub.matching_status and time.monotonic() < end:
            time.sleep(0.01)

    def _key(self, what: str) -> str:
        return sim_key(self.prefix, self.sim_id, what)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            b = decode_frame_bundle(sample.payload.to_bytes(), self.sim_id, self.n_cameras)
        except WireError:
            self.rejected += 1
            return
        with self._cond:
            self._frames.append(b)
            self._cond.notify_all()

    def fetch_info(self, timeout: float = 5.0) -> dict:
        return query_one(self.session, self._key("info"), timeout=timeout)

    def stats(self, timeout: float = 5.0) -> dict:
        """The simulator's counters (`SimStats`): frames, episodes, late and stale actions,
        rejects by kind."""
        return query_one(self.session, self._key("stats"), timeout=timeout)

    def control(self, command: Any, timeout: float = 10.0) -> dict:
        return query_one(self.session, self._key("control"),
                         encode({"version": SCHEMA_VERSION, "command": command}), timeout)

    def control_raw(self, payload: bytes, timeout: float = 10.0) -> dict:
        return query_one(self.session, self._key("control"), payload, timeout)

    def reset(self, seed: int, **kw: Any) -> int:
        """Starts an episode; returns its id. Frames of older episodes are discarded."""
        with self._cond:
            self._frames.clear()
        r = {"seed": seed}
        r.update({k: v for k, v in kw.items() if v is not None})
        return int(self.control({"reset": r})["episode"])

    def stop(self) -> int:
        return int(self.control("stop")["episode"])

    def send_action(self, episode: int, step: int, values: list[float]) -> None:
        self.send_raw(encode({"version": SCHEMA_VERSION, "sim_id": self.sim_id, "episode": episode,
                              "step": step, "values": [float(v) for v in values]}))

    def send_raw(self, payload: bytes) -> None:
        self._pub.put(payload)

    def next_frame(self, episode: int | None = None, step: int | None = None, timeout: float = 10.0) -> dict:
        """The next bundle (of `episode`/`step` if given; others are skipped)."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._frames:
                    b = self._frames.popleft()
                    if (episode is None or b["episode"] == episode) and (step is None or b["step"] == step):
                        return b
                remaining = end - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no frame (episode {episode}, step {step}) from {self.sim_id} in {timeout} s")
                self._cond.wait(remaining)

    def params(self, name: str = "*") -> list[dict]:
        out = []
        for _, p in query_all(self.session, param_key(self.prefix, self.sim_id, name)):
            if isinstance(p, QueryError):
                raise p
            out.append(_decode_versioned(p))
        return out

    def set_param(self, name: str, value: Any) -> dict:
        return query_one(self.session, param_key(self.prefix, self.sim_id, name) + "/set",
                         encode({"version": SCHEMA_VERSION, "value": value}))

    def close(self) -> None:
        for d in (self._sub, self._pub):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
