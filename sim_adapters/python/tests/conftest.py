"""Fixtures: simulators started as real subprocesses on loopback, driven by a pytest-side Zenoh
client. The same cases cover the Python adapters and the Rust built-in simulators
(`$EQUIBRIDGE_BIN sim`, default `<repo>/target/release/equibridge`; the test script builds it)."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from equibridge_adapters.client import SimClient, discover

REPO = Path(__file__).resolve().parents[3]
BIN = os.environ.get("EQUIBRIDGE_BIN", str(REPO / "target" / "release" / "equibridge"))
WIDTH, HEIGHT = 100, 33

# case -> (family, command builder)
CASES = {
    "mujoco_car": "ground",
    "highway": "ground",
    "jsbsim_flyer": "flying",
    "rust-ground": "ground",
    "rust-flying": "flying",
}


def free_port() -> int:
    """A free port below the kernel's ephemeral range, as bridge::session::free_tcp_port: a
    port from bind(0) may be taken by another process's bind(0) before our node listens on it."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            low = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    for _ in range(256):
        port = random.randrange(20000, low)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command(case: str, sim_id: str, port: int, prefix: str) -> list[str]:
    net = ["-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--prefix", prefix]
    size = ["--width", str(WIDTH), "--height", str(HEIGHT)]
    if case.startswith("rust-"):
        return [BIN, "sim", "--family", CASES[case], "--id", sim_id, *net, *size]
    return [sys.executable, "-m", f"equibridge_adapters.{case}", "--id", sim_id, *net, *size]


def client_session(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


@dataclass
class Harness:
    case: str
    family: str
    sim_id: str
    prefix: str
    proc: subprocess.Popen
    session: zenoh.Session
    client: SimClient
    log_path: Path
    port: int

    @property
    def is_python(self) -> bool:
        return not self.case.startswith("rust-")

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")


def start(case: str) -> Harness:
    """Starts one simulator process and waits for its liveliness token."""
    port = free_port()
    sim_id = f"{case.replace('_', '-')}-{uuid.uuid4().hex[:6]}"
    prefix = f"test-{uuid.uuid4().hex[:8]}/v1"
    log_path = Path(tempfile.mkstemp(prefix=f"eb-{case}-", suffix=".log")[1])
    env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"), SDL_VIDEODRIVER="offscreen")
    cmd = command(case, sim_id, port, prefix)
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    session = client_session(port)
    try:
        ids = []
        end = time.monotonic() + 60
        while sim_id not in ids:
            if proc.poll() is not None:
                raise RuntimeError(f"{cmd} exited with {proc.returncode}:\n{log_path.read_text()}")
            if time.monotonic() > end:
                raise RuntimeError(f"{case} did not announce itself in 60 s:\n{log_path.read_text()}")
            ids = discover(session, prefix, timeout=1.0)
        client = SimClient(session, prefix, sim_id)
    except BaseException:
        proc.kill()
        session.close()
        raise
    return Harness(case, CASES[case], sim_id, prefix, proc, session, client, log_path, port)


def stop(h: Harness) -> None:
    h.client.close()
    if h.proc.poll() is None:
        h.proc.send_signal(signal.SIGTERM)
        try:
            h.proc.wait(10)
        except subprocess.TimeoutExpired:
            h.proc.kill()
            h.proc.wait()
    h.session.close()


@pytest.fixture(scope="module", params=list(CASES))
def sim(request: pytest.FixtureRequest) -> Harness:
    h = start(request.param)
    yield h
    stop(h)
