"""The equibridge wire protocol (bridge/PROTOCOL.md, schema version 1) for Python simulators.

This module is the Python twin of the Rust `bridge` crate plus `sim_adapters/sim/src/adapter.rs`
and `episode.rs`: Zenoh session set-up from zenoh-style command-line flags, CBOR codecs with the
same validation order and reject kinds, the live-parameter service, the `Simulator` base class,
the IO-free `EpisodeCore` (driver modes, expert fallback, interventions with expert takeover,
`done`; replayed against `bridge/conformance/episodes.json` as the Rust core is), and the adapter
loop, which does the IO (lockstep stepping with a deadline, frames) and asks the core every
decision. Any simulator that subclasses `Simulator` is served with
`run_adapter(factory)`; `python -m equibridge_adapters.<name>` does exactly that.

Threading model: Zenoh delivers queries and samples on its own threads. `info` and `params`
queries are answered right there (they only read snapshots guarded by locks); `control` queries
and actions are handed to the single simulator thread through a bounded event queue, because
only that thread may touch the simulator (MuJoCo and pygame are not thread-safe).
"""

from __future__ import annotations

import abc
import argparse
import collections
import io
import json
import logging
import math
import os
import random
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cbor2
import numpy as np

log = logging.getLogger("equibridge")

SCHEMA_VERSION = 1
DEFAULT_PREFIX = "equibridge/v1"
RENDEZVOUS_PORT = 7447
DEFAULT_MAX_MESSAGE = 32 * 1024 * 1024
F32_MAX = float(np.finfo(np.float32).max)
NODE_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
PARAM_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
REJECT_KINDS = ("oversized", "malformed", "unknown_version", "id_mismatch", "non_finite", "bad_shape")
DRIVERS = ("expert", "policy", "fallback", "takeover")


# --------------------------------------------------------------------------------------------
# Errors and rejects
# --------------------------------------------------------------------------------------------


class WireError(Exception):
    """A message that must be rejected; `kind` is one of `REJECT_KINDS` (one counter each)."""

    def __init__(self, kind: str, message: str) -> None:
        assert kind in REJECT_KINDS, kind
        super().__init__(message)
        self.kind = kind
        self.message = message

    def __str__(self) -> str:
        return f"{self.kind.replace('_', ' ')}: {self.message}"


class SimError(Exception):
    """A simulator refused a request (unknown theme, invalid setting); becomes `bad_request`."""


class ParamError(Exception):
    """A parameter operation failed; `code` is the ErrorReply code to send."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class Rejects:
    """Per-kind reject counters with logging limited to once per second per kind, so a flood of
    bad messages never floods the log and never stops the node."""

    def __init__(self, log_every_s: float = 1.0) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self._last: dict[str, float] = {}
        self._every = log_every_s

    def record(self, key: str, err: WireError) -> None:
        with self._lock:
            self.counts[err.kind] += 1
            n = self.counts[err.kind]
            now = time.monotonic()
            last = self._last.get(err.kind)
            should_log = last is None or now - last >= self._every
            if should_log:
                self._last[err.kind] = now
        if should_log:
            log.warning("rejected message on %s: kind=%s total=%d: %s", key, err.kind, n, err)

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> dict[str, int]:
        with self._lock:
            return {k: v for k, v in self.counts.items() if v}


# --------------------------------------------------------------------------------------------
# Codec: CBOR with the Rust decoder's validation order
# --------------------------------------------------------------------------------------------


def encode(msg: Any) -> bytes:
    """One CBOR item; bytes become byte strings (major type 2), never arrays of integers."""
    return cbor2.dumps(msg)


def _is_uint(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**64


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


MAX_NESTING = 128  # arrays and maps, the message's own map included (as the Rust decoder)
MAX_CAMERA_NAMES = 64
MAX_EPISODE_STEPS = 10_000_000


def _nesting_ok(msg: Any) -> bool:
    """Whether `msg` nests at most MAX_NESTING containers deep (iterative: no recursion limit)."""
    stack = [(msg, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (list, dict)):
            if d > MAX_NESTING:
                return False
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return True


def _decode_versioned(payload: bytes, max_message: int = DEFAULT_MAX_MESSAGE) -> dict:
    """Size cap, CBOR well-formedness, then the version (checked before any field so that a newer
    schema is reported as such rather than as whatever field mismatch it causes)."""
    if len(payload) > max_message:
        raise WireError("oversized", f"message of {len(payload)} bytes is over the {max_message}-byte cap")
    try:
        stream = io.BytesIO(payload)
        msg = cbor2.CBORDecoder(stream).decode()
    except Exception as e:  # cbor2 raises several exception types for garbage; all mean malformed
        raise WireError("malformed", f"not CBOR: {e}") from None
    if stream.tell() != len(payload):
        raise WireError("malformed", f"{len(payload) - stream.tell()} bytes after the message")
    if not _nesting_ok(msg):
        raise WireError("malformed", f"nested deeper than {MAX_NESTING} arrays and maps")
    if not isinstance(msg, dict):
        raise WireError("malformed", f"expected a map, got {type(msg).__name__}")
    version = msg.get("version")
    if not (isinstance(version, int) and not isinstance(version, bool) and 0 <= version < 65536):
        raise WireError("malformed", f"missing or mistyped field version: {version!r}")
    if version != SCHEMA_VERSION:
        raise WireError("unknown_version", f"unknown schema version {version} (this node speaks {SCHEMA_VERSION})")
    return msg


def _finite_f32(v: float) -> bool:
    return math.isfinite(v) and abs(v) <= F32_MAX


def decode_action(payload: bytes, expected_sim: str | None, n_actions: int | None,
                  max_message: int = DEFAULT_MAX_MESSAGE) -> dict:
    """Validates an `Action`; an empty `values` list is accepted as an acknowledgement."""
    msg = _decode_versioned(payload, max_message)
    sim_id = msg.get("sim_id")
    if not isinstance(sim_id, str):
        raise WireError("malformed", f"missing or mistyped field sim_id: {sim_id!r}")
    for f in ("episode", "step"):
        if not _is_uint(msg.get(f)):
            raise WireError("malformed", f"missing or mistyped field {f}: {msg.get(f)!r}")
    values = msg.get("values")
    if not isinstance(values, list) or not all(_is_num(v) for v in values):
        raise WireError("malformed", f"missing or mistyped field values: {values!r}")
    if expected_sim is not None and sim_id != expected_sim:
        raise WireError("id_mismatch", f"message names {sim_id!r} but arrived on the key of {expected_sim!r}")
    values = [float(v) for v in values]
    if not all(_finite_f32(v) for v in values):
        raise WireError("non_finite", "non-finite number in values")
    if n_actions is not None and values and len(values) != n_actions:
        raise WireError("bad_shape", f"{len(values)} action values, expected {n_actions}")
    return {"version": SCHEMA_VERSION, "sim_id": sim_id, "episode": msg["episode"], "step": msg["step"],
            "values": values}


def decode_frame_bundle(payload: bytes, expected_sim: str | None, cameras: int | None,
                        max_message: int = DEFAULT_MAX_MESSAGE) -> dict:
    """Validates a `FrameBundle` as a learner must (image count and byte lengths, finiteness)."""
    b = _decode_versioned(payload, max_message)
    try:
        sim_id, image, images, state = b["sim_id"], b["image"], b["images"], b["state"]
        for f in ("episode", "step"):
            if not _is_uint(b[f]):
                raise WireError("malformed", f"mistyped field {f}")
        if not isinstance(sim_id, str) or not isinstance(images, list) or not isinstance(state, dict):
            raise WireError("malformed", "mistyped sim_id, images or state")
        if b["driver"] not in DRIVERS or not isinstance(b["done"], bool):
            raise WireError("malformed", f"bad driver {b['driver']!r} or done")
        w, h, enc = int(image["width"]), int(image["height"]), image["encoding"]
        nums = list(b["expert_action"]) + list(b["applied_action"]) + list(state["position"]) + [
            state["yaw"], state["speed"], state["cross_track_error"], state.get("vertical_error", 0.0),
            state["progress"], b["sim_time"]]
        if not all(_is_num(x) for x in nums) or not all(isinstance(i, bytes) for i in images):
            raise WireError("malformed", "mistyped numbers or images")
    except (KeyError, TypeError, ValueError) as e:
        raise WireError("malformed", f"missing or mistyped field: {e}") from None
    if expected_sim is not None and sim_id != expected_sim:
        raise WireError("id_mismatch", f"bundle names {sim_id!r} but arrived on the key of {expected_sim!r}")
    if not all(math.isfinite(float(x)) for x in nums):
        raise WireError("non_finite", "non-finite number in bundle")
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise WireError("bad_shape", f"image size {w}x{h} outside 1..=8192")
    if cameras is not None and len(images) != cameras:
        raise WireError("bad_shape", f"{len(images)} images for a rig of {cameras} cameras")
    if not images:
        raise WireError("bad_shape", "no images")
    if all(len(img) == 0 for img in images):
        raise WireError("bad_shape", "every image is empty")
    if enc == "rgb8":
        for i, img in enumerate(images):
            # Empty: a camera the episode did not ask to render (reset.cameras).
            if img and len(img) != w * h * 3:
                raise WireError("bad_shape", f"image {i} has {len(img)} bytes, {w}x{h} RGB8 needs {w * h * 3}")
    return b


@dataclass
class ResetRequest:
    seed: int
    theme: str | None = None
    driver: Any = None  # "expert" | "policy" | {"mixed": {"beta": float}}
    speed: float | None = None
    max_steps: int | None = None
    noise_seed: int | None = None
    cameras: list[str] | None = None  # render only these; the others' images are empty


def decode_control_request(payload: bytes) -> ResetRequest | str:
    """Returns a `ResetRequest` or the string "stop"; raises `WireError` naming the bad field."""
    msg = _decode_versioned(payload)
    cmd = msg.get("command")
    if cmd == "stop":
        return "stop"
    if not (isinstance(cmd, dict) and len(cmd) == 1 and isinstance(cmd.get("reset"), dict)):
        raise WireError("malformed", f"command must be \"stop\" or {{\"reset\": {{...}}}}, got {cmd!r}")
    r = cmd["reset"]
    seed = r.get("seed")
    if not _is_uint(seed):
        raise WireError("malformed", f"reset.seed must be an unsigned integer, got {seed!r}")
    theme = r.get("theme")
    if theme is not None and not isinstance(theme, str):
        raise WireError("malformed", f"reset.theme must be text, got {theme!r}")
    driver = r.get("driver")
    if driver is not None and driver not in ("expert", "policy"):
        ok = (isinstance(driver, dict) and len(driver) == 1 and isinstance(driver.get("mixed"), dict)
              and _is_num(driver["mixed"].get("beta")))
        if not ok:
            raise WireError("malformed", f"reset.driver must be \"expert\", \"policy\" or "
                                         f"{{\"mixed\": {{\"beta\": float}}}}, got {driver!r}")
        if not math.isfinite(float(driver["mixed"]["beta"])):
            raise WireError("non_finite", "non-finite number in reset.driver.mixed.beta")
    speed = r.get("speed")
    if speed is not None:
        if not _is_num(speed):
            raise WireError("malformed", f"reset.speed must be a number, got {speed!r}")
        if not math.isfinite(float(speed)):
            raise WireError("non_finite", "non-finite number in reset.speed")
    max_steps = r.get("max_steps")
    if max_steps is not None and not (_is_uint(max_steps) and max_steps < 2**32):
        raise WireError("malformed", f"reset.max_steps must be an unsigned integer, got {max_steps!r}")
    if max_steps is not None and max_steps > MAX_EPISODE_STEPS:
        raise WireError("bad_shape", f"reset.max_steps {max_steps} over the cap of {MAX_EPISODE_STEPS}")
    noise_seed = r.get("noise_seed")
    if noise_seed is not None and not _is_uint(noise_seed):
        raise WireError("malformed", f"reset.noise_seed must be an unsigned integer, got {noise_seed!r}")
    cameras = r.get("cameras")
    if cameras is not None and not (isinstance(cameras, list) and all(isinstance(c, str) for c in cameras)):
        raise WireError("malformed", f"reset.cameras must be a list of camera names, got {cameras!r}")
    if cameras is not None and len(cameras) > MAX_CAMERA_NAMES:
        raise WireError("malformed", f"reset.cameras: more than {MAX_CAMERA_NAMES} names")
    return ResetRequest(seed=seed, theme=theme, driver=driver,
                        speed=None if speed is None else float(speed), max_steps=max_steps,
                        noise_seed=noise_seed, cameras=cameras)


def error_reply(code: str, message: str) -> bytes:
    return encode({"version": SCHEMA_VERSION, "code": code, "message": message})


def camera_info(name: str, position: Sequence[float], yaw: float, pitch: float, roll: float,
                hfov_deg: float, label_correction: Sequence[float]) -> dict:
    """A `CameraInfo` map with plain Python floats (numpy scalars do not encode as CBOR)."""
    return {"name": name, "pose": {"position": [float(p) for p in position], "yaw": float(yaw),
                                   "pitch": float(pitch), "roll": float(roll)},
            "hfov_deg": float(hfov_deg), "label_correction": [float(c) for c in label_correction]}


# --------------------------------------------------------------------------------------------
# Live parameters
# --------------------------------------------------------------------------------------------


@dataclass
class _Param:
    value: Any
    kind: Any  # ("float", min, max) | ("int", min, max) | ("bool",) | ("str", choices)
    description: str


class ParamStore:
    """A node's typed parameters; set() validates (type, range, choices; an int is accepted for a
    float) so a bad value never reaches the simulator. Thread-safe: Zenoh threads set, the
    simulator thread reads at its next safe point (the next reset for rig settings)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._p: dict[str, _Param] = {}

    def register(self, name: str, kind: tuple, value: Any, description: str) -> None:
        if not PARAM_NAME_RE.match(name):
            raise ParamError("bad_request", f"invalid parameter name {name!r}")
        with self._lock:
            if name in self._p:
                raise ParamError("bad_request", f"parameter {name!r} is registered twice")
            self._p[name] = _Param(self._validate(name, kind, value), kind, description)

    def register_float(self, name: str, value: float, lo: float, hi: float, description: str) -> None:
        self.register(name, ("float", float(lo), float(hi)), float(value), description)

    def register_int(self, name: str, value: int, lo: int, hi: int, description: str) -> None:
        self.register(name, ("int", int(lo), int(hi)), int(value), description)

    def register_bool(self, name: str, value: bool, description: str) -> None:
        self.register(name, ("bool",), bool(value), description)

    def register_str(self, name: str, value: str, choices: Sequence[str], description: str) -> None:
        self.register(name, ("str", list(choices)), value, description)

    @staticmethod
    def _validate(name: str, kind: tuple, value: Any) -> Any:
        k = kind[0]
        expected = {"float": "float", "int": "integer", "bool": "bool", "str": "string"}[k]
        type_err = ParamError("type_mismatch", f"parameter {name!r} is a {expected}, got {value!r}")
        if k == "float":
            if not _is_num(value):
                raise type_err
            x = float(value)
            if not math.isfinite(x) or x < kind[1] or x > kind[2]:
                raise ParamError("out_of_range", f"parameter {name!r}: {value} is outside [{kind[1]}, {kind[2]}]")
            return x
        if k == "int":
            if not (isinstance(value, int) and not isinstance(value, bool)):
                raise type_err
            if value < kind[1] or value > kind[2]:
                raise ParamError("out_of_range", f"parameter {name!r}: {value} is outside [{kind[1]}, {kind[2]}]")
            return value
        if k == "bool":
            if not isinstance(value, bool):
                raise type_err
            return value
        if not isinstance(value, str):
            raise type_err
        if kind[1] and value not in kind[1]:
            raise ParamError("out_of_range", f"parameter {name!r}: {value!r} is not one of {kind[1]}")
        return value

    def set(self, name: str, value: Any) -> Any:
        with self._lock:
            p = self._p.get(name)
            if p is None:
                raise ParamError("unknown_param", f"no parameter {name!r}")
            p.value = self._validate(name, p.kind, value)
            return p.value

    def get(self, name: str, default: Any = None) -> Any:
        with self._lock:
            p = self._p.get(name)
            return default if p is None else p.value

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._p)

    def reply_for(self, node: str, name: str) -> dict | None:
        with self._lock:
            p = self._p.get(name)
            if p is None:
                return None
            k = p.kind
            kind: Any = ({"float": {"min": k[1], "max": k[2]}} if k[0] == "float" else
                         {"int": {"min": k[1], "max": k[2]}} if k[0] == "int" else
                         "bool" if k[0] == "bool" else {"str": {"choices": list(k[1])}})
            return {"version": SCHEMA_VERSION, "node": node, "name": name, "value": p.value,
                    "kind": kind, "description": p.description}


class _ParamQueryables:
    """The two queryables of a node's parameters; `undeclare()` ends both."""

    def __init__(self, reads: Any, sets: Any) -> None:
        self._q = (reads, sets)

    def undeclare(self) -> None:
        for q in self._q:
            q.undeclare()


def serve_params(session: Any, prefix: str, node: str, store: ParamStore) -> Any:
    """Declares the `{prefix}/params/{node}/*` (reads) and `…/*/set` (sets) queryables and
    returns them (keep them alive). Sets have keys of their own so that access control, which
    sees keys and not payloads, can allow reads without sets."""
    import zenoh

    def handle(query: Any, is_set: bool) -> None:
        try:
            qke = str(query.key_expr)
            name_key = qke[: -len("/set")] if is_set and qke.endswith("/set") else qke
            matching = []
            for name in store.names():
                key = f"{prefix}/params/{node}/{name}"
                if zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(name_key)):
                    matching.append((name, key))
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else b""
            value: Any = None
            has_value = False
            if raw:
                try:
                    req = _decode_versioned(raw)
                except WireError as e:
                    query.reply_err(error_reply("bad_request", f"{node}: param request rejected: {e}"))
                    return
                if req.get("value") is not None:
                    value, has_value = req["value"], True
                    if not isinstance(value, (bool, int, float, str)):
                        query.reply_err(error_reply("bad_request", f"{node}: value must be a bool, integer, "
                                                                   f"float or text, got {value!r}"))
                        return
                    if isinstance(value, float) and not math.isfinite(value):
                        query.reply_err(error_reply("bad_request", f"{node}: non-finite number in value"))
                        return
            if is_set and not has_value:
                query.reply_err(error_reply("bad_request", f"{node}: a set needs a value"))
                return
            if not is_set and has_value:
                query.reply_err(error_reply("bad_request", f"{node}: a set goes to {name_key}/set (reads and "
                                                           "sets have keys of their own, so that access "
                                                           "control can tell them apart)"))
                return
            if not has_value:
                # A wildcard read matching nothing here stays silent: other nodes answer. A
                # concrete one names this node, so silence would read as "nobody there".
                if not matching and "*" not in name_key:
                    name = name_key.rsplit("/", 1)[-1]
                    query.reply_err(error_reply("unknown_param", f"{node}: no parameter {name!r}"))
                    return
                for name, key in matching:
                    r = store.reply_for(node, name)
                    if r is not None:
                        query.reply(key, encode(r))
                return
            concrete = "*" not in name_key
            if not concrete:
                if matching:
                    query.reply_err(error_reply("bad_request", "setting a parameter needs one concrete "
                                                               "node/name, not a wildcard"))
                return
            if not matching:
                name = name_key.rsplit("/", 1)[-1]
                query.reply_err(error_reply("unknown_param", f"{node}: no parameter {name!r}"))
                return
            name, key = matching[0]
            try:
                store.set(name, value)
            except ParamError as e:
                query.reply_err(error_reply(e.code, f"{node}: {e.message}"))
                return
            log.info("parameter %s set over Zenoh to %r", name, store.get(name))
            query.reply(f"{key}/set", encode(store.reply_for(node, name)))
        except Exception:  # never let a query kill the Zenoh callback thread
            log.exception("params query failed")

    reads = session.declare_queryable(f"{prefix}/params/{node}/*", lambda q: handle(q, False))
    sets = session.declare_queryable(f"{prefix}/params/{node}/*/set", lambda q: handle(q, True))
    return _ParamQueryables(reads, sets)


# --------------------------------------------------------------------------------------------
# Zenoh session from zenoh-style flags
# --------------------------------------------------------------------------------------------


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    """The flags every equibridge node takes, named as in zenoh's examples and the Rust side."""
    g = p.add_argument_group("zenoh")
    g.add_argument("-c", "--zenoh-config", dest="config", metavar="FILE", help="Zenoh configuration file (JSON5)")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], help="Zenoh mode")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast scouting")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="any Zenoh configuration key with a JSON5 value (repeatable)")
    g.add_argument("--prefix", default=os.environ.get("EQUIBRIDGE_PREFIX", DEFAULT_PREFIX),
                   help="key-space prefix shared by every node of an experiment (env EQUIBRIDGE_PREFIX)")


CONFIG_PATH_KEYS = (
    "transport/link/tls/root_ca_certificate", "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate", "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate", "transport/auth/usrpwd/dictionary_file",
)

CLIENT_CONNECT_TIMEOUT_MS = 10_000
"""How long a client keeps trying to reach its router at start (Zenoh's default is one try)."""


def zenoh_config(args: argparse.Namespace) -> Any:
    """The Zenoh configuration the flags describe (raises ValueError with the bad flag named)."""
    import zenoh

    if args.config:
        try:
            config = zenoh.Config.from_file(args.config)
        except Exception as e:
            raise ValueError(f"{args.config}: {e}") from e
        # As on the Rust side: relative certificate and users-file paths are relative to the
        # config file, not to wherever the node happens to start.
        base = os.path.dirname(os.path.abspath(args.config))
        for key in CONFIG_PATH_KEYS:
            try:
                value = json.loads(config.get_json(key))
            except Exception:
                continue
            if isinstance(value, str) and not os.path.isabs(value):
                config.insert_json5(key, json.dumps(os.path.join(base, value)))
    else:
        config = zenoh.Config()
    if args.mode:
        config.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        config.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.listen:
        config.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.no_multicast_scouting:
        config.insert_json5("scouting/multicast/enabled", "false")
    # As on the Rust side: Zenoh's clients try their router once; nodes of one experiment are
    # often started together, so keep trying for a while unless the user chose a timeout.
    if config.get_json("connect/timeout_ms") == "null":
        config.insert_json5("connect/timeout_ms",
                            f"{{ router: -1, peer: -1, client: {CLIENT_CONNECT_TIMEOUT_MS} }}")
    for kv in args.cfg:
        k, sep, v = kv.partition(":")
        if not sep:
            raise ValueError(f"--cfg {kv!r}: expected KEY:VALUE")
        try:
            config.insert_json5(k, v)
        except Exception as e:
            raise ValueError(f"--cfg {kv!r}: {e}") from e
    return config


def _has_topology(args: argparse.Namespace) -> bool:
    return bool(args.config or args.connect or args.listen or (args.mode and args.mode != "peer")
                or any(c.startswith(("listen", "connect")) for c in args.cfg))


def open_session(args: argparse.Namespace) -> Any:
    """Opens the session; with no topology flag, the same one-machine rendezvous as the Rust side:
    listen on tcp/127.0.0.1:7447, or if that is taken connect to it and listen on an ephemeral
    port, so nodes meet without multicast (which containers and CI often lack)."""
    import zenoh

    if not getattr(open_session, "_log_init", False):
        zenoh.init_log_from_env_or("error")
        open_session._log_init = True  # type: ignore[attr-defined]
    config = zenoh_config(args)
    if _has_topology(args):
        return zenoh.open(config)
    rendezvous = f"tcp/127.0.0.1:{RENDEZVOUS_PORT}"
    first = zenoh_config(args)
    first.insert_json5("listen/endpoints", json.dumps([rendezvous]))
    try:
        return zenoh.open(first)
    except zenoh.ZError as e:
        log.debug("rendezvous port taken (%s); connecting to it instead", e)
        config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        config.insert_json5("connect/endpoints", json.dumps([rendezvous]))
        return zenoh.open(config)


# --------------------------------------------------------------------------------------------
# The simulator interface
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# The episode core (no IO): the Python twin of Rust's `sim::episode`
# --------------------------------------------------------------------------------------------

LATE_IN_A_ROW_WARNING = 10
"""Late actions in a row after which a simulator says, once per streak, that nobody seems to
answer: Zenoh reports a matching subscriber even when access control drops every message, so
this is where a misconfigured ACL or a vanished learner becomes visible."""

TIME_EPS = 1e-9
"""Slack when comparing accumulated simulated time with a takeover's end: `dt` added step by step
does not sum exactly to the takeover's length, and the takeover must last the same number of
steps in every language (a takeover ends when `sim_time + TIME_EPS >= takeover_until`)."""


def _clamp(v: float, s: dict) -> float:
    return min(max(float(v), s["min"]), s["max"])


def sanitize_expert(raw: Iterable[float], specs: Sequence[dict]) -> list[float]:
    """The expert's action as it may go out: each value clamped to its spec's range, a non-finite
    one replaced by 0 (learners reject bundles whose expert contradicts the `SimInfo`, and a NaN
    must never leave a simulator)."""
    return [_clamp(v, s) if math.isfinite(float(v)) else 0.0 for v, s in zip(raw, specs, strict=False)]


@dataclass(frozen=True)
class StepOutcome:
    """What one step did to the episode."""

    intervened: bool = False  # the vehicle left the course and the expert took over
    done: bool = False  # the episode ended with this step


class EpisodeCore:
    """One running episode's state and every decision of the adapter loop, without IO: who drives
    each step, when a takeover starts and ends, when the episode ends, which actions may go out.
    Mirrors Rust's `sim::episode::EpisodeCore`; both are replayed against
    `bridge/conformance/episodes.json`.

    `mode` is "expert", "policy" or ("mixed", beta); drivers are the strings of `DRIVERS`."""

    def __init__(self, id: int, mode: Any, max_steps: int, noise_seed: int) -> None:
        self.id = id
        self.mode = mode
        self.max_steps = max_steps
        self.step = 0  # steps taken (the step of the next frame)
        self.sim_time = 0.0
        self.interventions = 0
        self.applied: list[float] = []  # the action applied in the last step
        self.driver = "expert"  # and who chose it
        self.takeover_until: float | None = None
        self.rng = random.Random(noise_seed ^ 0x5EEDD1CE)
        self.late_in_a_row = 0

    @property
    def episode(self) -> int:
        return self.id

    @property
    def intervening(self) -> bool:
        """Whether the expert has taken over after an intervention."""
        return self.takeover_until is not None

    def note_action(self, lockstep: bool, arrived: bool) -> str:
        """Counts the step's action: "on_time", "late", or "warn" (late, and the
        LATE_IN_A_ROW_WARNING-th time in a row: say so once). Free-running steps are never late."""
        if not lockstep or arrived:
            self.late_in_a_row = 0
            return "on_time"
        self.late_in_a_row += 1
        return "warn" if self.late_in_a_row == LATE_IN_A_ROW_WARNING else "late"

    def choose(self, expert: Sequence[float], got: Sequence[float] | None,
               specs: Sequence[dict]) -> tuple[list[float], str]:
        """The action to apply and who chose it, from the (sanitised) expert action and the
        learner's action if one came (empty: "use your expert"). Clamped to `specs`."""
        expert = list(expert)
        if self.intervening:
            action, driver = expert, "takeover"
        elif self.mode == "expert":
            action, driver = expert, "expert"
        elif got is None:
            action, driver = expert, "fallback"
        elif len(got) == 0:
            action, driver = expert, "expert"
        elif self.mode == "policy":
            action, driver = list(got), "policy"
        else:
            _, beta = self.mode
            if self.rng.random() < beta:
                action, driver = expert, "expert"
            else:
                action, driver = list(got), "policy"
        return [_clamp(v, s) for v, s in zip(action, specs, strict=False)], driver

    def stepped(self, action: Sequence[float], driver: str, dt: float, off_course: bool, finished: bool,
                takeover_s: float) -> StepOutcome:
        """The simulator applied `action` for one step: advance time, start or end a takeover
        (`takeover_s` simulated seconds of expert driving after leaving the course), decide
        whether the episode is over."""
        self.step += 1
        self.sim_time += float(dt)
        self.applied = [float(v) for v in action]
        self.driver = driver
        intervened = False
        if self.takeover_until is not None:
            if self.sim_time + TIME_EPS >= self.takeover_until:
                self.takeover_until = None
        elif off_course:
            self.interventions += 1
            self.takeover_until = self.sim_time + float(takeover_s)
            intervened = True
        return StepOutcome(intervened=intervened, done=bool(finished) or self.step >= self.max_steps)

    def step_failed(self) -> StepOutcome:
        """The simulator failed to step: the episode ends here, its last frame repeating the state
        it is in (no step is counted)."""
        return StepOutcome(intervened=False, done=True)


# --------------------------------------------------------------------------------------------
# The adapter loop
# --------------------------------------------------------------------------------------------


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
        return f"{self.prefix}/sim/{self.cfg.id}/{what}"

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
        return _Running(EpisodeCore(ep, mode, max_steps, noise_seed), wanted=wanted)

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
        if core.step == 0 and not publisher.matching_status:
            # Routes to a subscriber that just appeared may still be forming; a lost step-0
            # bundle would stall a lockstep learner until the deadline.
            t_end = time.monotonic() + 0.5
            while not publisher.matching_status and time.monotonic() < t_end:
                time.sleep(0.005)
        try:
            publisher.put(encode(bundle))
            self.stats.frames += 1
        except Exception as e:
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
        token = s.liveliness().declare_token(f"{self.prefix}/alive/sim/{self.cfg.id}")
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


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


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
