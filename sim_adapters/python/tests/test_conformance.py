"""Protocol conformance, run against every simulator (Python adapters and Rust built-ins), each a
real subprocess driven over real Zenoh (loopback TCP, no multicast)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import time
from pathlib import Path

import cbor2
import pytest

from conftest import BIN, CASES, HEIGHT, WIDTH, Harness, start, stop
from equibridge_adapters.client import QueryError, discover
from equibridge_adapters.protocol import SCHEMA_VERSION, encode

STANDARD_PARAMS = {"speed", "camera_offset", "width", "height", "action_deadline_ms", "lockstep",
                   "max_steps", "takeover_s"}


def mid_action(info: dict, frac: float = 0.7) -> list[float]:
    """A valid non-trivial action: `frac` of the way from min to max of each dimension."""
    return [a["min"] + frac * (a["max"] - a["min"]) for a in info["actions"]]


def close(a: list[float], b: list[float], tol: float = 1e-5) -> bool:
    return len(a) == len(b) and all(abs(x - y) <= tol * max(1.0, abs(y)) for x, y in zip(a, b, strict=True))


def test_info_is_valid(sim: Harness) -> None:
    info = sim.client.fetch_info()
    assert info["version"] == SCHEMA_VERSION
    assert info["sim_id"] == sim.sim_id
    assert info["family"] == sim.family
    names = [c["name"] for c in info["cameras"]]
    want = ["left", "center", "right"] + (["top", "bottom"] if sim.family == "flying" else [])
    assert sorted(names) == sorted(want)
    assert info["image"] == {"width": WIDTH, "height": HEIGHT, "encoding": "rgb8"}
    n = len(info["actions"])
    assert n == (1 if sim.family == "ground" else 2)
    for a in info["actions"]:
        assert a["min"] < a["max"] and isinstance(a["name"], str) and isinstance(a["unit"], str)
    # Each simulator derives its corrections from its own expert (or uses the paper's): their
    # values differ, their directions do not. Left steers right (+), top descends (+).
    corr = {c["name"]: c["label_correction"] for c in info["cameras"]}
    assert corr["center"] == pytest.approx([0.0] * n)
    assert corr["left"][0] > 0 and corr["right"] == pytest.approx([-v for v in corr["left"]])
    if sim.family == "flying":
        assert corr["left"][1] == pytest.approx(0.0)
        assert corr["top"][0] == pytest.approx(0.0) and corr["top"][1] > 0
        assert corr["bottom"] == pytest.approx([-v for v in corr["top"]])
    for c in info["cameras"]:
        assert len(c["pose"]["position"]) == 3 and all(math.isfinite(x) for x in c["pose"]["position"])
        assert 0 < c["hfov_deg"] < 180
    ep = info["episode"]
    assert ep["dt"] > 0 and ep["max_steps"] >= 1 and isinstance(ep["lockstep"], bool)
    assert ep["action_deadline_ms"] >= 1 and ep["takeover_s"] >= 0 and ep["themes"]


def test_reset_publishes_step0(sim: Harness) -> None:
    c = sim.client
    themes = c.info["episode"]["themes"]
    ep = c.reset(11, theme=themes[-1], max_steps=20)
    assert ep >= 1
    f = c.next_frame(ep, 0)
    assert f["step"] == 0 and f["sim_id"] == sim.sim_id and f["done"] is False
    # The route tag, so that observers (a recorder) can tell episodes apart.
    assert f["route"] == {"seed": 11, "theme": themes[-1]}
    assert f["sim_time"] == 0
    assert f["applied_action"] == []
    assert len(f["images"]) == len(c.info["cameras"])
    assert all(len(img) == WIDTH * HEIGHT * 3 for img in f["images"])
    assert len(f["expert_action"]) == len(c.info["actions"])
    st = f["state"]
    assert st["interventions"] == 0 and st["intervening"] is False
    assert 0 <= st["progress"] <= 1 and abs(st["cross_track_error"]) < 1.0
    assert abs(st["vertical_error"]) < 1.0  # every adapter says it; 0 on the ground
    # Images are not blank: the scene has some contrast.
    img = f["images"][1]
    assert max(img) - min(img) > 30
    # A second reset gives a new episode id.
    ep2 = c.reset(11, max_steps=20)
    assert ep2 > ep
    assert c.next_frame(ep2, 0)["route"] == {"seed": 11, "theme": themes[0]}
    c.stop()


def test_policy_actions_are_applied_in_lockstep(sim: Harness) -> None:
    c = sim.client
    ep = c.reset(3, driver="policy", max_steps=50)
    c.next_frame(ep, 0)
    act = mid_action(c.info, 0.6)
    c.send_action(ep, 0, act)
    f = c.next_frame(ep, 1)
    assert f["driver"] == "policy"
    assert close(f["applied_action"], act)
    # Out-of-range values are clamped to the declared ranges.
    c.send_action(ep, 1, [a["max"] * 10 for a in c.info["actions"]])
    f = c.next_frame(ep, 2)
    assert close(f["applied_action"], [a["max"] for a in c.info["actions"]])
    # An empty action is an acknowledgement: the expert's action for that state is applied.
    expert = f["expert_action"]
    c.send_action(ep, 2, [])
    f = c.next_frame(ep, 3)
    assert f["driver"] == "expert" and close(f["applied_action"], expert)
    c.stop()


def test_mixed_mode_extremes(sim: Harness) -> None:
    c = sim.client
    for beta, want in ((1.0, "expert"), (0.0, "policy")):
        ep = c.reset(5, driver={"mixed": {"beta": beta}}, max_steps=10)
        c.next_frame(ep, 0)
        for t in range(3):
            c.send_action(ep, t, mid_action(c.info, 0.5))
            assert c.next_frame(ep, t + 1)["driver"] == want
    c.stop()


def test_withheld_action_falls_back_to_expert(sim: Harness) -> None:
    c = sim.client
    c.set_param("action_deadline_ms", 150)
    try:
        ep = c.reset(4, driver="policy", max_steps=10)
        f0 = c.next_frame(ep, 0)
        t0 = time.monotonic()
        f = c.next_frame(ep, 1, timeout=5)
        waited = time.monotonic() - t0
        assert f["driver"] == "fallback"
        assert close(f["applied_action"], f0["expert_action"])
        assert waited >= 0.1
        # The late action for step 0 is stale now and ignored (and counted); step 1 still works
        # and applies its own values, not the stale ones.
        stale_before = c.stats()["stale_actions"]
        stale, fresh = mid_action(c.info, 0.1), mid_action(c.info, 0.9)
        c.send_action(ep, 0, stale)
        c.send_action(ep, 1, fresh)
        f = c.next_frame(ep, 2)
        assert f["driver"] == "policy"
        assert close(f["applied_action"], fresh) and not close(f["applied_action"], stale), f["applied_action"]
        assert c.stats()["stale_actions"] == stale_before + 1
    finally:
        c.set_param("action_deadline_ms", 1000)
        c.stop()


def test_expert_episode_paced_by_acks_ends_with_done(sim: Harness) -> None:
    c = sim.client
    ep = c.reset(2, driver="expert", max_steps=6)
    f = c.next_frame(ep, 0)
    frames = [f]
    for t in range(6):
        # In expert mode policy values are ignored; an ack paces the episode.
        c.send_action(ep, t, [] if t % 2 == 0 else mid_action(c.info))
        f = c.next_frame(ep, t + 1)
        assert f["driver"] == "expert"
        assert close(f["applied_action"], frames[-1]["expert_action"])
        assert f["sim_time"] == pytest.approx((t + 1) * c.info["episode"]["dt"], rel=1e-4)
        frames.append(f)
    assert [x["done"] for x in frames] == [False] * 6 + [True]
    assert frames[-1]["state"]["progress"] > 0
    # After done the simulator waits for a reset: more acks give no frames.
    c.send_action(ep, 6, [])
    with pytest.raises(TimeoutError):
        c.next_frame(ep, timeout=0.5)
    assert c.stop() == 0


def test_an_episode_can_ask_for_some_cameras(sim: Harness) -> None:
    c = sim.client
    names = [cam["name"] for cam in c.info["cameras"]]
    ep = c.reset(11, max_steps=5, cameras=[names[1]])
    f = c.next_frame(ep, 0)
    lens = [len(img) for img in f["images"]]
    assert lens == [WIDTH * HEIGHT * 3 if i == 1 else 0 for i in range(len(names))]
    c.stop()


def test_control_bad_arguments_are_bad_request(sim: Harness) -> None:
    c = sim.client
    cases = [
        ({"seed": 1, "theme": "moon"}, "moon"),
        ({"seed": 1, "speed": -1.0}, "speed"),
        ({"seed": "abc"}, "seed" if sim.is_python else None),
        ({"seed": 1, "driver": {"mixed": {"beta": 2.0}}}, "beta"),
        ({"seed": 1, "max_steps": 0}, "max_steps"),
        ({"seed": 1, "cameras": ["periscope"]}, "periscope"),
    ]
    for reset, field in cases:
        with pytest.raises(QueryError) as e:
            c.control({"reset": reset})
        assert e.value.code == "bad_request", (reset, e.value)
        if field:
            assert field in e.value.message, (reset, e.value.message)
    with pytest.raises(QueryError) as e:
        c.control_raw(b"\xff\x00garbage")
    assert e.value.code == "bad_request"
    with pytest.raises(QueryError) as e:
        c.control_raw(encode({"version": 99, "command": "stop"}))
    assert e.value.code == "bad_request"
    # Still serving.
    ep = c.reset(1, max_steps=3)
    c.next_frame(ep, 0)
    c.stop()


CORPUS = Path(__file__).resolve().parents[3] / "bridge" / "corpus"
# Reject kinds an action decoder reaches whatever the simulator's action count.
COUNT_FREE = ("malformed", "unknown_version", "id_mismatch", "non_finite", "oversized")


def corpus(decoder: str, sim_id: str) -> list[tuple[dict, bytes]]:
    """The shared malformed corpus (bridge/corpus) for `decoder`, addressed to `sim_id`: the
    cases are written for simulator "g0", whose id is re-encoded as this one's."""
    out = []
    for case in json.loads((CORPUS / "manifest.json").read_text()):
        if case["decoder"] != decoder:
            continue
        data = (CORPUS / f"{case['name']}.cbor").read_bytes()
        data = data.replace(b"\x62g0", cbor2.dumps(sim_id))
        if case.get("pad_to"):
            data = data.ljust(case["pad_to"], b"\0")
        out.append((case, data))
    return out


def test_malformed_actions_are_rejected_and_the_sim_goes_on(sim: Harness) -> None:
    c = sim.client
    n = len(c.info["actions"])
    ep = c.reset(6, driver="policy", max_steps=10)
    c.next_frame(ep, 0)
    before = c.stats()
    cases = corpus("action", sim.sim_id)
    for _, data in cases:
        c.send_raw(data)
    wrong_length = cbor2.dumps({"version": SCHEMA_VERSION, "sim_id": sim.sim_id, "episode": ep, "step": 0,
                                "values": [0.01] * (n + 2)})
    c.send_raw(wrong_length)
    good = mid_action(c.info, 0.3)
    c.send_action(ep, 0, good)
    f = c.next_frame(ep, 1, timeout=10)
    assert f["driver"] == "policy" and close(f["applied_action"], good)
    c.send_action(ep, 1, good)
    assert c.next_frame(ep, 2)["driver"] == "policy"
    after = c.stats()
    assert after["sim_id"] == sim.sim_id and after["frames"] >= before["frames"] + 2
    delta = {k: after["rejects"].get(k, 0) - before["rejects"].get(k, 0) for k in after["rejects"]}
    for kind in COUNT_FREE:
        want = sum(1 for case, _ in cases if case["expect"] == kind)
        assert delta.get(kind, 0) == want, (kind, delta)
    assert delta.get("bad_shape", 0) >= 1, delta
    c.stop()


def test_malformed_control_requests_get_bad_request_and_are_counted(sim: Harness) -> None:
    c = sim.client
    before = c.stats()
    cases = [(case, data) for case, data in corpus("control", sim.sim_id) if case["expect"] != "ok"]
    for case, data in cases:
        with pytest.raises(QueryError) as e:
            c.control_raw(data)
        assert e.value.code == "bad_request", (case["name"], e.value)
    after = c.stats()
    for kind in {case["expect"] for case, _ in cases}:
        want = sum(1 for case, _ in cases if case["expect"] == kind)
        got = after["rejects"].get(kind, 0) - before["rejects"].get(kind, 0)
        assert got == want, (kind, got, want)
    ep = c.reset(1, max_steps=3)  # still serving
    c.next_frame(ep, 0)
    c.stop()


def test_params_get_set_and_invalid_sets(sim: Harness) -> None:
    c = sim.client
    all_params = {p["name"]: p for p in c.params("*")}
    assert STANDARD_PARAMS <= set(all_params)
    for p in all_params.values():
        assert p["node"] == sim.sim_id and p["version"] == SCHEMA_VERSION
    assert all_params["lockstep"]["kind"] == "bool"
    assert all_params["width"]["value"] == WIDTH
    assert "float" in all_params["speed"]["kind"]
    one = c.params("max_steps")
    assert len(one) == 1 and one[0]["kind"]["int"]["min"] >= 1
    try:
        r = c.set_param("max_steps", 123)
        assert r["value"] == 123 and r["name"] == "max_steps"
        assert c.fetch_info()["episode"]["max_steps"] == 123
        # An integer is accepted for a float parameter.
        assert c.set_param("takeover_s", 5)["value"] == pytest.approx(5.0)
        for name, value, code in [("no_such_param", 1, "unknown_param"), ("lockstep", 5, "type_mismatch"),
                                  ("max_steps", "ten", "type_mismatch"), ("width", 5000, "out_of_range"),
                                  ("speed", -3.0, "out_of_range")]:
            with pytest.raises(QueryError) as e:
                c.set_param(name, value)
            assert e.value.code == code, (name, value, e.value)
        with pytest.raises(QueryError) as e:
            c.set_param("*", 1)
        assert e.value.code == "bad_request"
        # A read of a parameter the node does not have is answered, not met with silence.
        with pytest.raises(QueryError) as e:
            c.params("no_such_param")
        assert e.value.code == "unknown_param" and "no_such_param" in e.value.message
        # Rig settings apply at the next reset.
        c.set_param("width", 64)
        c.set_param("height", 24)
        ep = c.reset(1, max_steps=3)
        f = c.next_frame(ep, 0)
        assert f["image"]["width"] == 64 and all(len(i) == 64 * 24 * 3 for i in f["images"])
    finally:
        c.set_param("max_steps", 600)
        c.set_param("takeover_s", 6.0)
        c.set_param("width", WIDTH)
        c.set_param("height", HEIGHT)
    ep = c.reset(1, max_steps=3)
    assert len(c.next_frame(ep, 0)["images"][0]) == WIDTH * HEIGHT * 3
    c.stop()


def test_leaving_the_course_triggers_an_intervention(sim: Harness) -> None:
    c = sim.client
    c.set_param("takeover_s", 0.5)
    try:
        ep = c.reset(8, driver="policy", max_steps=200)
        f = c.next_frame(ep, 0)
        extreme = [a["max"] for a in c.info["actions"]]
        t = 0
        while not f["state"]["intervening"] and t < 150:
            c.send_action(ep, t, extreme)
            t += 1
            f = c.next_frame(ep, t)
        assert f["state"]["intervening"] and f["state"]["interventions"] == 1
        assert f["driver"] == "policy"
        c.send_action(ep, t, extreme)
        t += 1
        f = c.next_frame(ep, t)
        assert f["driver"] == "takeover"
    finally:
        c.set_param("takeover_s", 6.0)
        c.stop()


def test_survives_a_mutation_fuzz_campaign(sim: Harness) -> None:
    """`equibridge fuzz sim`: mutated actions, control and parameter queries (bridge::fuzz), then
    a clean episode; every query must be answered. Parameters it set are restored after."""
    params = {p["name"]: p["value"] for p in sim.client.params("*")}
    cmd = [BIN, "fuzz", "sim", "--id", sim.sim_id, "--count", "5000", "--seed", "11",
           "--pid", str(sim.proc.pid), "-m", "client", "-e", f"tcp/127.0.0.1:{sim.port}",
           "--no-multicast-scouting", "--prefix", sim.prefix]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    # Whole lines: "0 unanswered" alone would also match "10 unanswered".
    assert re.search(r"^query replies: \d+ ok, \d+ error replies, 0 unanswered$", r.stdout, re.M), r.stdout
    assert re.search(r"^then a clean 5-step policy episode: ok$", r.stdout, re.M), r.stdout
    assert sim.proc.poll() is None, "the simulator died"
    for name, value in params.items():
        sim.client.set_param(name, value)


@pytest.mark.parametrize("case", list(CASES))
def test_liveliness_token_disappears_when_killed(case: str) -> None:
    h = start(case)
    try:
        assert h.sim_id in discover(h.session, h.prefix, timeout=5)
        h.proc.kill()  # SIGKILL: no graceful undeclare
        h.proc.wait()
        end = time.monotonic() + 20
        while h.sim_id in discover(h.session, h.prefix, timeout=0.3):
            assert time.monotonic() < end, "token still alive 20 s after kill"
            time.sleep(0.1)
    finally:
        stop(h)
