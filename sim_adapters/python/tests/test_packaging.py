"""The package's extras and console scripts, and what an adapter says when its extra is missing
(the simulator's import is blocked in a subprocess, so this runs with every extra installed)."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
PROJECT = tomllib.loads(PYPROJECT.read_text())["project"]

# adapter module -> (extra, console script, packages its simulator needs)
ADAPTERS = {
    "mujoco_car": ("mujoco", "equibridge-mujoco-car", ["mujoco"]),
    "highway": ("highway", "equibridge-highway", ["highway_env", "gymnasium"]),
    "jsbsim_flyer": ("jsbsim", "equibridge-jsbsim", ["jsbsim"]),
}

# Run in a fresh interpreter: a meta path finder that refuses the packages named in argv[1]
# (as if not installed), then the adapter started as `python -m` would start it.
BLOCKED_RUN = """
import runpy, sys
blocked = set(sys.argv[1].split(","))
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, Block())
module = sys.argv[2]
sys.argv = [module, "--id", "x-0"]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def dist_name(requirement: str) -> str:
    """`highway-env==1.12.1` -> `highway-env`."""
    for i, ch in enumerate(requirement):
        if ch in "<>=!~[; ":
            return requirement[:i]
    return requirement


def test_core_dependencies_are_only_zenoh_cbor_numpy() -> None:
    assert PROJECT["dependencies"] == ["eclipse-zenoh==1.10.2", "cbor2>=5.6", "numpy>=1.26"]


def test_extras_are_declared_with_the_requirements_pins() -> None:
    extras = PROJECT["optional-dependencies"]
    assert extras["mujoco"] == ["mujoco>=4.0,<4.1"]
    assert sorted(extras["highway"]) == ["gymnasium>=1.0", "highway-env==1.12.1"]
    assert extras["jsbsim"] == ["jsbsim==1.3.3"]
    assert extras["gym"] == ["gymnasium>=1.0"]
    simulators = {r for name in ("mujoco", "highway", "jsbsim", "gym") for r in extras[name]}
    assert set(extras["all"]) == simulators
    for name in ("test", "dev"):
        assert {dist_name(r) for r in extras[name]} >= {"pytest", "ruff"}, name
        assert "ruff==0.17.7" in extras[name]
    # requirements.txt (what scripts/setup installs) pins the same versions.
    pins = {line.strip() for line in (PYPROJECT.parent / "requirements.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")}
    for name in ("mujoco", "highway", "jsbsim", "gym", "test"):
        assert set(extras[name]) <= pins, (name, set(extras[name]) - pins)


@pytest.mark.parametrize("module", list(ADAPTERS))
def test_console_script_is_the_adapters_main(module: str) -> None:
    _, script, _ = ADAPTERS[module]
    target = PROJECT["scripts"][script]
    assert target == f"equibridge_adapters.{module}:main"
    mod_name, func = target.split(":")
    assert callable(getattr(importlib.import_module(mod_name), func))


@pytest.mark.parametrize("module,blocked", [(m, p) for m, (_, _, ps) in ADAPTERS.items() for p in ps])
def test_adapter_without_its_extra_says_which_to_install(module: str, blocked: str) -> None:
    extra = ADAPTERS[module][0]
    r = subprocess.run([sys.executable, "-c", BLOCKED_RUN, blocked, f"equibridge_adapters.{module}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    want = f"equibridge-adapters[{extra}] is needed: pip install 'equibridge-adapters[{extra}]'"
    assert lines[0].startswith(want), lines[0]
    assert blocked in lines[0], lines[0]


def test_core_modules_import_without_any_extra() -> None:
    """`equibridge_adapters` and its core modules need only zenoh, cbor2 and numpy."""
    code = BLOCKED_RUN.split("module = sys.argv[2]")[0] + (
        "import importlib\n"
        "for m in ['', '.keys', '.wire', '.codec', '.rejects', '.params', '.session', '.simulator',\n"
        "          '.episode', '.adapter', '.extras', '.client', '.protocol']:\n"
        "    importlib.import_module('equibridge_adapters' + m)\n"
        "from equibridge_adapters.protocol import Simulator, run_adapter  # the compatibility names\n"
        "try:\n"
        "    import equibridge_adapters.gym\n"
        "except ImportError as e:\n"
        "    print(e)\n")
    r = subprocess.run([sys.executable, "-c", code, "mujoco,highway_env,gymnasium,jsbsim,pygame"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith("equibridge-adapters[gym] is needed"), r.stdout
