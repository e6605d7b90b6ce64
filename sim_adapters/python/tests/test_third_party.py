"""A learner written from bridge/PROTOCOL.md alone, as an outsider would: only `zenoh`, `cbor2`
and the standard library, nothing from `equibridge_adapters`. It drives the built-in Rust
simulators (started as real processes), so a protocol change that the document does not say
breaks this test."""

from __future__ import annotations

import os
import subprocess
import threading
import time
import uuid
from pathlib import Path

import cbor2
import pytest
import zenoh

from conftest import free_port  # test plumbing only: picks a port, knows no protocol

BIN = os.environ.get("EQUIBRIDGE_BIN", str(Path(__file__).resolve().parents[3] / "target" / "release" / "equibridge"))
VERSION = 1


def query(session: zenoh.Session, key: str, payload: bytes | None = None, timeout: float = 5.0) -> dict:
    """One reply's CBOR map; an error reply (ErrorReply) raises with its code."""
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return cbor2.loads(reply.ok.payload.to_bytes())
        err = cbor2.loads(reply.err.payload.to_bytes())
        raise LookupError(err["code"], err["message"])
    raise TimeoutError(key)


@pytest.fixture(params=["ground", "flying"])
def sim(request: pytest.FixtureRequest):
    port = free_port()
    prefix = f"outsider-{uuid.uuid4().hex[:8]}/v1"
    sim_id = f"{request.param}-x"
    proc = subprocess.Popen([BIN, "sim", "--family", request.param, "--id", sim_id, "--width", "64",
                             "--height", "24", "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting",
                             "--prefix", prefix], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "{ router: -1, peer: -1, client: 20000 }")
    session = zenoh.open(conf)
    yield session, prefix, sim_id
    session.close()
    proc.terminate()
    proc.wait(10)


def test_an_outsider_learner_runs_an_episode(sim) -> None:
    session, prefix, sim_id = sim
    # Discovery: the liveliness token comes last, so once it is there everything is served.
    end = time.monotonic() + 30
    ids: list[str] = []
    while sim_id not in ids:
        assert time.monotonic() < end, "no liveliness token"
        ids = [str(r.ok.key_expr).rsplit("/", 1)[-1]
               for r in session.liveliness().get(f"{prefix}/alive/sim/*", timeout=1.0) if r.ok is not None]
    base = f"{prefix}/sim/{sim_id}"
    info = query(session, f"{base}/info")
    assert info["version"] == VERSION and info["sim_id"] == sim_id
    names = [c["name"] for c in info["cameras"]]
    assert "center" in names
    w, h = info["image"]["width"], info["image"]["height"]
    assert (w, h, info["image"]["encoding"]) == (64, 24, "rgb8")
    n = len(info["actions"])
    assert all(len(c["label_correction"]) == n for c in info["cameras"])

    frames: list[dict] = []
    cond = threading.Condition()

    def on_frame(sample: zenoh.Sample) -> None:
        with cond:
            frames.append(cbor2.loads(sample.payload.to_bytes()))
            cond.notify_all()

    sub = session.declare_subscriber(f"{base}/frames", on_frame)
    pub = session.declare_publisher(f"{base}/action", congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)  # let the subscription reach the simulator before the reset publishes step 0
    steps = 8
    reset = {"version": VERSION, "command": {"reset": {"seed": 3, "theme": info["episode"]["themes"][-1],
                                                       "driver": "policy", "max_steps": steps}}}
    episode = query(session, f"{base}/control", cbor2.dumps(reset))["episode"]
    mid = [0.5 * (a["min"] + a["max"]) for a in info["actions"]]
    got = []
    for step in range(steps + 1):
        with cond:
            assert cond.wait_for(lambda step=step: any(f["episode"] == episode and f["step"] == step for f in frames),
                                 10), step
            f = next(f for f in frames if f["episode"] == episode and f["step"] == step)
        got.append(f)
        assert len(f["images"]) == len(names) and all(isinstance(i, bytes) and len(i) == w * h * 3 for i in f["images"])
        assert len(f["expert_action"]) == n
        assert 0.0 <= f["state"]["progress"] <= 1.0
        if step > 0:
            assert f["driver"] == "policy" and len(f["applied_action"]) == n
        if f["done"]:
            break
        pub.put(cbor2.dumps({"version": VERSION, "sim_id": sim_id, "episode": episode, "step": step, "values": mid}))
    # An episode of max_steps has max_steps + 1 bundles, the last one done.
    assert [f["step"] for f in got] == list(range(steps + 1)) and got[-1]["done"]

    # The simulator counts a frame once its put returns, which may be just after the frame
    # arrived here: give the counter a moment to catch up with the last one.
    end = time.monotonic() + 2.0
    stats = query(session, f"{base}/stats")
    while stats["frames"] < steps + 1 and time.monotonic() < end:
        time.sleep(0.02)
        stats = query(session, f"{base}/stats")
    assert stats["sim_id"] == sim_id and stats["frames"] >= steps + 1 and stats["late_actions"] == 0, stats
    speed = query(session, f"{prefix}/params/{sim_id}/speed")
    assert speed["node"] == sim_id and "float" in speed["kind"]
    # An integer set on a float parameter is stored and echoed as a float.
    set_reply = query(session, f"{prefix}/params/{sim_id}/speed/set", cbor2.dumps({"version": VERSION, "value": 7}))
    assert set_reply["value"] == 7.0 and isinstance(set_reply["value"], float)
    with pytest.raises(LookupError) as e:
        query(session, f"{prefix}/params/{sim_id}/no_such")
    assert e.value.args[0] == "unknown_param"
    with pytest.raises(LookupError) as e:
        query(session, f"{base}/control", cbor2.dumps({"version": VERSION, "command": {"reset": {"seed": "x"}}}))
    assert e.value.args[0] == "bad_request" and "seed" in e.value.args[1]
    sub.undeclare()
    pub.undeclare()
