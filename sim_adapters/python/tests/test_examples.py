"""The example simulators (examples/python-sim and examples/rust-sim), each started as a real
subprocess on loopback Zenoh and driven through one lockstep policy episode."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest

from conftest import REPO, client_session, free_port
from equibridge_adapters.client import SimClient, discover

WIDTH, HEIGHT = 64, 24
PY_EXAMPLE = REPO / "examples" / "python-sim" / "corridor_sim.py"
RUST_EXAMPLE = REPO / "target" / "release" / "corridor-sim"


def example_command(kind: str) -> list[str]:
    if kind == "python":
        return [sys.executable, str(PY_EXAMPLE)]
    if not RUST_EXAMPLE.exists():
        pytest.skip(f"{RUST_EXAMPLE} is not built (cargo build --release -p equibridge-example-sim)")
    return [str(RUST_EXAMPLE)]


@pytest.mark.parametrize("kind", ["python", "rust"])
def test_example_runs_a_lockstep_policy_episode(kind: str) -> None:
    port = free_port()
    sim_id = f"corridor-{kind}-{uuid.uuid4().hex[:6]}"
    prefix = f"test-{uuid.uuid4().hex[:8]}/v1"
    cmd = [*example_command(kind), "--id", sim_id, "--width", str(WIDTH), "--height", str(HEIGHT),
           "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--prefix", prefix]
    log_path = Path(tempfile.mkstemp(prefix=f"eb-example-{kind}-", suffix=".log")[1])
    env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    session = client_session(port)
    client = None
    try:
        end = time.monotonic() + 60
        while sim_id not in discover(session, prefix, timeout=1.0):
            assert proc.poll() is None, f"{cmd} exited with {proc.returncode}:\n{log_path.read_text()}"
            assert time.monotonic() < end, f"{kind} example did not announce itself:\n{log_path.read_text()}"
        client = SimClient(session, prefix, sim_id)
        info = client.info
        assert info["family"] == "ground" and info["episode"]["themes"] == ["corridor"]
        assert [c["name"] for c in info["cameras"]] == ["left", "center", "right"]
        corr = {c["name"]: c["label_correction"][0] for c in info["cameras"]}
        assert corr["left"] > 0 and corr["center"] == pytest.approx(0.0)
        assert corr["right"] == pytest.approx(-corr["left"])
        assert [(a["min"], a["max"]) for a in info["actions"]] == [(-1.0, 1.0)]

        ep = client.reset(3, driver="policy", max_steps=4)
        f = client.next_frame(ep, 0)
        assert (f["step"], f["driver"], f["done"], f["applied_action"]) == (0, "expert", False, [])
        assert len(f["images"]) == 3 and all(len(img) == WIDTH * HEIGHT * 3 for img in f["images"])
        assert f["image"] == {"width": WIDTH, "height": HEIGHT, "encoding": "rgb8"}
        assert max(f["images"][1]) - min(f["images"][1]) > 30  # road, lines, grass and sky
        assert f["expert_action"] == [pytest.approx(0.0)]  # seed 3 starts in the middle

        # (action sent, driver expected, applied expected; None: the frame's expert)
        plan = [([0.3], "policy", [0.3]), ([], "expert", None), ([5.0], "policy", [1.0]), ([-0.2], "policy", [-0.2])]
        for step, (values, driver, applied) in enumerate(plan):
            expert = f["expert_action"]
            client.send_action(ep, step, values)
            f = client.next_frame(ep, step + 1)
            assert f["driver"] == driver, f"step {step + 1}"
            assert f["applied_action"] == pytest.approx(expert if applied is None else applied, abs=1e-6)
            assert len(f["images"]) == 3 and len(f["expert_action"]) == 1
            assert f["done"] is (step + 1 == 4)
            assert f["state"]["position"][0] == pytest.approx(5.0 * 0.05 * (step + 1), abs=1e-4)
        # Steering right moved the vehicle right, and the expert steers back left.
        assert f["state"]["cross_track_error"] > 0 and f["expert_action"][0] < 0
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        session.close()
    assert proc.returncode in (0, -signal.SIGTERM), log_path.read_text()
