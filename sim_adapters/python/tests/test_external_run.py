"""`equibridge learn` (the Rust learner, in its own process) runs a short experiment against each
Python adapter over Zenoh: expert episodes to collect, policy episodes to evaluate, and a
results.json with every configured setup."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import pytest

from conftest import BIN, REPO, free_port

# adapter -> (family, representation theme, policy theme)
ADAPTERS = {
    "mujoco_car": ("ground", "rural", "urban"),
    "highway": ("ground", "day", "day"),
    "jsbsim_flyer": ("flying", "park", "field"),
}


def tiny_config(family: str, rep_theme: str, policy_theme: str) -> str:
    other = "flying" if family == "ground" else "ground"
    other_themes = {"ground": ("rural", "urban"), "flying": ("park", "city")}[other]
    return f"""
name = "external"
families = ["{family}"]
seeds = [0]
share_representation = true
setups = ["center", "equivariant"]
device = "cpu"
threads = 1
[model]
variant = "quick"
[representation.train]
epochs = 1
quiet = true
[policy]
epochs = 2
quiet = true
[collect]
routes = [1]
steps = 25
[dagger]
iterations = 0
routes = [2]
steps = 20
[eval]
routes = [101]
steps = 20
[sims]
per_family = 1
discovery_timeout_s = 60.0
[themes.{family}]
representation = "{rep_theme}"
policy = "{policy_theme}"
[themes.{other}]
representation = "{other_themes[0]}"
policy = "{other_themes[1]}"
"""


@pytest.mark.parametrize("adapter", list(ADAPTERS))
def test_rust_learner_runs_an_experiment_on_the_adapter(adapter: str) -> None:
    family, rep_theme, policy_theme = ADAPTERS[adapter]
    port = free_port()
    prefix = f"ext-{uuid.uuid4().hex[:8]}/v1"
    net = ["--no-multicast-scouting", "--prefix", prefix]
    tmp = Path(tempfile.mkdtemp(prefix=f"eb-ext-{adapter}-"))
    cfg = tmp / "tiny.toml"
    cfg.write_text(tiny_config(family, rep_theme, policy_theme))
    env = dict(os.environ, SDL_VIDEODRIVER="offscreen", RUST_LOG="info,zenoh=warn")
    sim_log = open(tmp / "sim.log", "w")
    sim = subprocess.Popen(
        [sys.executable, "-m", f"equibridge_adapters.{adapter}", "--id", f"{adapter.replace('_', '-')}-0",
         "--width", "96", "--height", "32", "-l", f"tcp/127.0.0.1:{port}", *net],
        stdout=sim_log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    try:
        run_dir = tmp / "run"
        learner = subprocess.run(
            [BIN, "learn", "--config", str(cfg), "--run-dir", str(run_dir), "-e", f"tcp/127.0.0.1:{port}", *net],
            capture_output=True, text=True, timeout=600, env=env, cwd=REPO)
        assert learner.returncode == 0, learner.stderr[-4000:] + (tmp / "sim.log").read_text()[-2000:]
        results = json.loads((run_dir / "results.json").read_text())
        rows = results["rows"]
        setups = {r["setup"] for r in rows}
        # The adapter's own expert drives the held-out route too (the `expert` row).
        expected = {"center", "equivariant", "expert"}
        if rep_theme != policy_theme:
            expected.add("equivariant-in-dist")
        assert setups == expected, setups
        for r in rows:
            assert r["family"] == family
            assert len(r["episodes"]) == 1
            ep = r["episodes"][0]
            assert ep["steps"] == 20, ep
            assert ep["sim_id"] == f"{adapter.replace('_', '-')}-0"
        # The expert demonstrations really came from this adapter.
        info = subprocess.run([BIN, "dataset", "info", str(run_dir / "data" / f"{family}-{policy_theme}")],
                              capture_output=True, text=True, check=True).stdout
        assert re.search(r"^samples: 26$", info, re.M), info
        report = run_dir / "report.md"
        assert report.is_file(), f"no {report}"
        assert re.search(r"^\| center \|", report.read_text(), re.M), report.read_text()[-2000:]
    finally:
        sim.kill()
        sim.wait()
        sim_log.close()
