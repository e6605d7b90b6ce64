"""Replays `bridge/conformance/episodes.json` against the Python `EpisodeCore`, step by step, as
the Rust test `conformance_cases` (sim_adapters/sim/src/episode.rs) does against the Rust core, so
the two adapter loops cannot drift apart."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from equibridge_adapters.protocol import EpisodeCore, sanitize_expert

CASES_PATH = Path(__file__).resolve().parents[3] / "bridge" / "conformance" / "episodes.json"
DOC = json.loads(CASES_PATH.read_text())
CASES = DOC["cases"]
EXPECT_KEYS = {"expert_sent", "late", "driver", "applied", "intervening", "interventions", "step", "done"}


def num(v: Any) -> float:
    """A number, or a non-finite one written as "NaN", "Infinity" or "-Infinity"."""
    return float(v)


def nums(v: list) -> list[float]:
    return [num(x) for x in v]


def mode_of(v: Any) -> Any:
    """The serde form of a DriverMode as `Adapter._start_episode` produces it."""
    if isinstance(v, dict):
        return ("mixed", float(v["mixed"]["beta"]))
    assert v in ("expert", "policy"), v
    return v


def test_there_are_enough_cases() -> None:
    assert len(CASES) >= 10


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_case(case: dict) -> None:
    name = case["name"]
    specs = [{"min": num(a["min"]), "max": num(a["max"])} for a in case["actions"]]
    lockstep = bool(case["lockstep"])
    dt, takeover_s = float(case["dt"]), float(case["takeover_s"])
    core = EpisodeCore(1, mode_of(case["mode"]), int(case["max_steps"]), 0)
    ended = False
    n = 0
    for step in case["steps"]:
        for _ in range(int(step.get("repeat", 1))):
            n += 1
            at = f"{name}, step {n}"
            assert not ended, f"{at}: the episode had already ended"
            expert = sanitize_expert(nums(step["expert"]), specs)
            got = None if step["action"] is None else nums(step["action"])
            late = core.note_action(lockstep, got is not None)
            action, driver = core.choose(expert, got, specs)
            if step.get("step_fails", False):
                outcome = core.step_failed()
            else:
                outcome = core.stepped(action, driver, dt, bool(step.get("off_course", False)),
                                       bool(step.get("finished", False)), takeover_s)
            ended = outcome.done
            e = step["expect"]
            # An expectation this replay does not know would be skipped silently, not checked.
            assert set(e) <= EXPECT_KEYS, f"{at}: unknown expectations {sorted(set(e) - EXPECT_KEYS)}"
            if "expert_sent" in e:
                assert expert == nums(e["expert_sent"]), f"{at}: expert_sent"
            if "late" in e:
                assert e["late"] in ("on_time", "late", "warn"), f"{at}: unknown late {e['late']}"
                assert late == e["late"], f"{at}: late"
            if "driver" in e:
                assert core.driver == e["driver"], f"{at}: driver"
            if "applied" in e:
                assert core.applied == nums(e["applied"]), f"{at}: applied"
            if "intervening" in e:
                assert core.intervening == e["intervening"], f"{at}: intervening"
            if "interventions" in e:
                assert core.interventions == e["interventions"], f"{at}: interventions"
            if "step" in e:
                assert core.step == e["step"], f"{at}: step"
            if "done" in e:
                assert outcome.done == e["done"], f"{at}: done"
