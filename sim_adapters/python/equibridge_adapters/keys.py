"""The key space (as Rust's `bridge::keys`): the default prefix, what a node id and a parameter
name may be, and every key expression the Python nodes build, so that no module spells one."""

from __future__ import annotations

import re

DEFAULT_PREFIX = "equibridge/v1"
NODE_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
PARAM_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def sim_key(prefix: str, sim_id: str, what: str) -> str:
    """`{prefix}/sim/{sim_id}/{what}`, `what` one of info, frames, action, control, stats."""
    return f"{prefix}/sim/{sim_id}/{what}"


def alive_key(prefix: str, role: str, node: str) -> str:
    """`{prefix}/alive/{role}/{node}`, the liveliness token of a node (`*` for any)."""
    return f"{prefix}/alive/{role}/{node}"


def param_key(prefix: str, node: str, name: str) -> str:
    """`{prefix}/params/{node}/{name}` (reads); a set goes to the same key plus `/set`."""
    return f"{prefix}/params/{node}/{name}"
