"""The episode core without IO (as Rust's `sim::episode`): who drives each step, takeovers, when
an episode ends. Both cores replay `bridge/conformance/episodes.json`, so they cannot drift."""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

LATE_IN_A_ROW_WARNING = 10
"""Late actions in a row after which a simulator says, once per streak, that nobody seems to
answer: Zenoh reports a matching subscriber even when access control drops every message, so
this is where a misconfigured ACL or a vanished learner becomes visible."""

TIME_EPS = 1e-9
"""Slack when comparing accumulated simulated time with a takeover's end: `dt` added step by step
does not sum exactly to the takeover's length, and the takeover must last the same number of
steps in every language (a takeover ends when `sim_time + TIME_EPS >= takeover_until`)."""


def _clamp(v: float, s: dict) -> float:
    return min(max(float(v), s["min"]), s["max"])


def sanitize_expert(raw: Iterable[float], specs: Sequence[dict]) -> list[float]:
    """The expert's action as it may go out: each value clamped to its spec's range, a non-finite
    one replaced by 0 (learners reject bundles whose expert contradicts the `SimInfo`, and a NaN
    must never leave a simulator)."""
    return [_clamp(v, s) if math.isfinite(float(v)) else 0.0 for v, s in zip(raw, specs, strict=False)]


@dataclass(frozen=True)
class StepOutcome:
    """What one step did to the episode."""

    intervened: bool = False  # the vehicle left the course and the expert took over
    done: bool = False  # the episode ended with this step


class EpisodeCore:
    """One running episode's state and every decision of the adapter loop, without IO: who drives
    each step, when a takeover starts and ends, when the episode ends, which actions may go out.
    Mirrors Rust's `sim::episode::EpisodeCore`; both are replayed against
    `bridge/conformance/episodes.json`.

    `mode` is "expert", "policy" or ("mixed", beta); drivers are the strings of `DRIVERS`."""

    def __init__(self, id: int, mode: Any, max_steps: int, noise_seed: int) -> None:
        self.id = id
        self.mode = mode
        self.max_steps = max_steps
        self.step = 0  # steps taken (the step of the next frame)
        self.sim_time = 0.0
        self.interventions = 0
        self.applied: list[float] = []  # the action applied in the last step
        self.driver = "expert"  # and who chose it
        self.takeover_until: float | None = None
        self.rng = random.Random(noise_seed ^ 0x5EEDD1CE)
        self.late_in_a_row = 0

    @property
    def episode(self) -> int:
        return self.id

    @property
    def intervening(self) -> bool:
        """Whether the expert has taken over after an intervention."""
        return self.takeover_until is not None

    def note_action(self, lockstep: bool, arrived: bool) -> str:
        """Counts the step's action: "on_time", "late", or "warn" (late, and the
        LATE_IN_A_ROW_WARNING-th time in a row: say so once). Free-running steps are never late."""
        if not lockstep or arrived:
            self.late_in_a_row = 0
            return "on_time"
        self.late_in_a_row += 1
        return "warn" if self.late_in_a_row == LATE_IN_A_ROW_WARNING else "late"

    def choose(self, expert: Sequence[float], got: Sequence[float] | None,
               specs: Sequence[dict]) -> tuple[list[float], str]:
        """The action to apply and who chose it, from the (sanitised) expert action and the
        learner's action if one came (empty: "use your expert"). Clamped to `specs`."""
        expert = list(expert)
        if self.intervening:
            action, driver = expert, "takeover"
        elif self.mode == "expert":
            action, driver = expert, "expert"
        elif got is None:
            action, driver = expert, "fallback"
        elif len(got) == 0:
            action, driver = expert, "expert"
        elif self.mode == "policy":
            action, driver = list(got), "policy"
        else:
            _, beta = self.mode
            if self.rng.random() < beta:
                action, driver = expert, "expert"
            else:
                action, driver = list(got), "policy"
        return [_clamp(v, s) for v, s in zip(action, specs, strict=False)], driver

    def stepped(self, action: Sequence[float], driver: str, dt: float, off_course: bool, finished: bool,
                takeover_s: float) -> StepOutcome:
        """The simulator applied `action` for one step: advance time, start or end a takeover
        (`takeover_s` simulated seconds of expert driving after leaving the course), decide
        whether the episode is over."""
        self.step += 1
        self.sim_time += float(dt)
        self.applied = [float(v) for v in action]
        self.driver = driver
        intervened = False
        if self.takeover_until is not None:
            if self.sim_time + TIME_EPS >= self.takeover_until:
                self.takeover_until = None
        elif off_course:
            self.interventions += 1
            self.takeover_until = self.sim_time + float(takeover_s)
            intervened = True
        return StepOutcome(intervened=intervened, done=bool(finished) or self.step >= self.max_steps)

    def step_failed(self) -> StepOutcome:
        """The simulator failed to step: the episode ends here, its last frame repeating the state
        it is in (no step is counted)."""
        return StepOutcome(intervened=False, done=True)
