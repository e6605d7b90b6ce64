"""In-process checks of the Python simulators' sign conventions and of the codecs (no Zenoh)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cbor2
import pytest

from equibridge_adapters.protocol import (
    ParamError,
    ParamStore,
    RigConfig,
    WireError,
    decode_action,
    decode_control_request,
)

RIG = RigConfig(0.25, 40, 16)


def make(name: str):
    if name == "mujoco_car":
        from equibridge_adapters.mujoco_car import MujocoCar
        return MujocoCar(RIG)
    if name == "highway":
        from equibridge_adapters.highway import HighwaySim
        return HighwaySim(RIG)
    from equibridge_adapters.jsbsim_flyer import JsbsimFlyer
    return JsbsimFlyer(RIG)


@pytest.mark.parametrize("name", ["mujoco_car", "highway", "jsbsim_flyer"])
def test_turning_right_gives_positive_cross_track_error(name: str) -> None:
    sim = make(name)
    try:
        theme = sim.themes()[0]
        sim.reset(1, theme, 40.0 if sim.family() == "flying" else 8.0, 1)
        right = [a["max"] if i == 0 else 0.0 for i, a in enumerate(sim.actions())]
        for _ in range(30 if sim.family() == "flying" else 6):
            sim.step(right)
        assert sim.state()["cross_track_error"] > 0.3
        # The expert steers back left (negative first action).
        assert sim.expert_action()[0] < 0
        # The expert alone stays on course for a while.
        sim.reset(1, theme, 40.0 if sim.family() == "flying" else 8.0, 1)
        for _ in range(100):
            sim.step(sim.expert_action())
            assert not sim.off_course()
        assert 0 < sim.state()["progress"] < 1
        imgs = sim.render()
        assert len(imgs) == len(sim.cameras()) and all(i.shape == (16, 40, 3) for i in imgs)
    finally:
        sim.close()


def test_action_decoder_reject_kinds() -> None:
    ok = {"version": 1, "sim_id": "a", "episode": 1, "step": 0, "values": [0.5]}
    assert decode_action(cbor2.dumps(ok), "a", 1)["values"] == [0.5]
    assert decode_action(cbor2.dumps(dict(ok, values=[])), "a", 1)["values"] == []
    cases = [(b"\xff", "malformed"), (cbor2.dumps(dict(ok, version=3)), "unknown_version"),
             (cbor2.dumps(dict(ok, sim_id="b")), "id_mismatch"),
             (cbor2.dumps(dict(ok, values=[math.nan])), "non_finite"),
             (cbor2.dumps(dict(ok, values=[1e39])), "non_finite"),
             (cbor2.dumps(dict(ok, values=[1.0, 2.0])), "bad_shape"),
             (cbor2.dumps(dict(ok, step=-1)), "malformed"), (cbor2.dumps(dict(ok, values=[True])), "malformed")]
    for payload, kind in cases:
        with pytest.raises(WireError) as e:
            decode_action(payload, "a", 1)
        assert e.value.kind == kind
    with pytest.raises(WireError) as e:
        decode_action(b"\xa0" * 100, "a", 1, max_message=10)
    assert e.value.kind == "oversized"


def test_control_decoder_names_fields() -> None:
    reset = {"seed": 3, "driver": {"mixed": {"beta": 0.5}}}
    r = decode_control_request(cbor2.dumps({"version": 1, "command": {"reset": reset}}))
    assert r.seed == 3 and r.driver == {"mixed": {"beta": 0.5}}
    assert decode_control_request(cbor2.dumps({"version": 1, "command": "stop"})) == "stop"
    for reset, field in [({"seed": "x"}, "seed"), ({"seed": 1, "speed": "fast"}, "speed"),
                         ({"seed": 1, "driver": "autopilot"}, "driver"), ({"seed": 1, "noise_seed": -2}, "noise_seed")]:
        with pytest.raises(WireError) as e:
            decode_control_request(cbor2.dumps({"version": 1, "command": {"reset": reset}}))
        assert field in str(e.value)


def test_param_store_validation() -> None:
    p = ParamStore()
    p.register_float("lr", 0.1, 0.0, 1.0, "learning rate")
    p.register_int("n", 3, 1, 10, "count")
    p.register_str("mode", "a", ["a", "b"], "mode")
    assert p.set("lr", 1) == 1.0
    for name, v, code in [("lr", 2.0, "out_of_range"), ("lr", True, "type_mismatch"), ("n", 2.5, "type_mismatch"),
                          ("mode", "c", "out_of_range"), ("x", 1, "unknown_param")]:
        with pytest.raises(ParamError) as e:
            p.set(name, v)
        assert e.value.code == code
    assert p.reply_for("node", "mode")["kind"] == {"str": {"choices": ["a", "b"]}}


def test_clients_keep_trying_their_router_unless_told_otherwise() -> None:
    import argparse
    import json

    from equibridge_adapters.protocol import CLIENT_CONNECT_TIMEOUT_MS, add_zenoh_args, zenoh_config

    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    default = zenoh_config(p.parse_args(["-m", "client", "-e", "tcp/127.0.0.1:20001"]))
    assert json.loads(default.get_json("connect/timeout_ms"))["client"] == CLIENT_CONNECT_TIMEOUT_MS
    chosen = zenoh_config(p.parse_args(["-m", "client", "--cfg", "connect/timeout_ms:0"]))
    assert json.loads(chosen.get_json("connect/timeout_ms")) == 0


# --- the malformed corpus shared with the Rust decoders (bridge/corpus) ---------------------

CORPUS = Path(__file__).resolve().parents[3] / "bridge" / "corpus"


def corpus_cases(*decoders: str) -> list[tuple[dict, bytes]]:
    """`(case, message)` for the cases of `decoders`, padded as the manifest says."""
    manifest = json.loads((CORPUS / "manifest.json").read_text())
    out = []
    for case in manifest:
        if case["decoder"] in decoders:
            data = (CORPUS / f"{case['name']}.cbor").read_bytes()
            if case.get("pad_to"):
                data = data.ljust(case["pad_to"], b"\0")
            out.append((case, data))
    return out


def python_verdict(decoder: str, data: bytes) -> str:
    try:
        if decoder == "action":
            decode_action(data, "g0", 1)
        else:
            decode_control_request(data)
    except WireError as e:
        return e.kind
    return "ok"


@pytest.mark.parametrize("case,data", corpus_cases("action", "control"),
                         ids=lambda x: x["name"] if isinstance(x, dict) else "")
def test_python_decoders_agree_with_the_corpus(case: dict, data: bytes) -> None:
    assert python_verdict(case["decoder"], data) == case["expect"], case["why"]
