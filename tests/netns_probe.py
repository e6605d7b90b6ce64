"""Run by tests/multihost.rs inside a network namespace: as one user of the secure configs,
publish actions to a simulator (with a foreign sim_id, so that any that arrive are counted as
`id_mismatch`), try to set one of its parameters, and read its counters. Prints one JSON line.

usage: netns_probe.py CONFIG ROUTER_ENDPOINT USER PREFIX SIM_ID"""

import argparse
import json
import sys
import time

import cbor2

from equibridge_adapters.client import QueryError, query_one
from equibridge_adapters.codec import encode
from equibridge_adapters.session import zenoh_config


def main() -> None:
    config, endpoint, user, prefix, sim = sys.argv[1:6]
    args = argparse.Namespace(
        config=config, mode=None, connect=[endpoint], listen=[], no_multicast_scouting=True,
        cfg=[f'transport/auth/usrpwd/user:"{user}"', "transport/shared_memory/enabled:false"],
        prefix=prefix)
    import zenoh

    session = zenoh.open(zenoh_config(args))
    out: dict = {"user": user}
    pub = session.declare_publisher(f"{prefix}/sim/{sim}/action")
    time.sleep(1.0)
    for step in range(20):
        pub.put(cbor2.dumps({"version": 1, "sim_id": "not-" + sim, "episode": 1, "step": step, "values": [0.0]}))
    try:
        r = query_one(session, f"{prefix}/params/{sim}/speed/set",
                      encode({"version": 1, "value": 9.5}), timeout=3.0)
        out["set"] = r["value"]
    except QueryError as e:
        out["set"] = f"refused: {e.code}"
    try:
        out["read"] = query_one(session, f"{prefix}/params/{sim}/speed", timeout=3.0)["value"]
    except QueryError as e:
        out["read"] = f"refused: {e.code}"
    time.sleep(1.0)
    try:
        out["stats"] = query_one(session, f"{prefix}/sim/{sim}/stats", timeout=3.0)
    except QueryError as e:
        out["stats"] = f"refused: {e.code}"
    print(json.dumps(out), flush=True)
    session.close()


if __name__ == "__main__":
    main()
