"""Zenoh session set-up from zenoh-style command-line flags (as Rust's `bridge::session`),
with the same one-machine rendezvous when no topology is given."""

from __future__ import annotations

import argparse
import json
import logging
import os
from typing import Any

from .keys import DEFAULT_PREFIX

log = logging.getLogger("equibridge")

RENDEZVOUS_PORT = 7447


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
