"""The live-parameter service (as Rust's `bridge::params`): typed, validated parameters and the
queryables that read and set them over Zenoh."""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .codec import _decode_versioned, _is_num, encode, error_reply
from .keys import PARAM_NAME_RE, param_key
from .wire import SCHEMA_VERSION, WireError

log = logging.getLogger("equibridge")


class ParamError(Exception):
    """A parameter operation failed; `code` is the ErrorReply code to send."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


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
                key = param_key(prefix, node, name)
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

    reads = session.declare_queryable(param_key(prefix, node, "*"), lambda q: handle(q, False))
    sets = session.declare_queryable(param_key(prefix, node, "*") + "/set", lambda q: handle(q, True))
    return _ParamQueryables(reads, sets)
