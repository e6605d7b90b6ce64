//! The episode core, without IO: who drives each step, when a takeover starts and ends, when
//! an episode ends, and which actions may go out.
//!
//! The adapter loop (here and in Python's `equibridge_adapters.adapter`) does the IO — waits for actions,
//! steps the simulator, publishes frames — and asks this core every decision. Its cases are
//! stored as data in `bridge/conformance/episodes.json` and replayed by `cargo test` and by
//! pytest against both languages' cores, so the two loops cannot drift apart again.

use bridge::wire::{ActionSpec, Driver, DriverMode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Late actions in a row after which a simulator says, once per streak, that nobody seems
/// to answer: Zenoh reports a matching subscriber even when access control drops every
/// message, so this is where a misconfigured ACL or a vanished learner becomes visible.
pub const LATE_IN_A_ROW_WARNING: u32 = 10;

/// Slack when comparing accumulated simulated time with a takeover's end: `dt` added step by
/// step does not sum exactly to the takeover's length, and the takeover must last the same
/// number of steps in every language.
pub const TIME_EPS: f64 = 1e-9;

/// The expert's action as it may go out: each value clamped to its declared range, a
/// non-finite one replaced by 0 (learners reject bundles whose expert contradicts the
/// `SimInfo`, and a NaN must never leave a simulator).
pub fn sanitize_expert(raw: &[f32], ranges: &[ActionSpec]) -> Vec<f32> {
    raw.iter()
        .zip(ranges)
        .map(|(v, s)| {
            if v.is_finite() {
                v.clamp(s.min, s.max)
            } else {
                0.0
            }
        })
        .collect()
}

/// Whether this step's action came in time (lockstep only counts late actions).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Timeliness {
    OnTime,
    Late,
    /// Late, and the [`LATE_IN_A_ROW_WARNING`]th time in a row: say so once.
    LateWarn,
}

/// What one step did to the episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct StepOutcome {
    /// The vehicle left the course and the expert took over.
    pub intervened: bool,
    /// The episode ended with this step.
    pub done: bool,
}

/// What the simulator reported after stepping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AfterStep {
    /// Simulated seconds of the step.
    pub dt: f64,
    pub off_course: bool,
    pub finished: bool,
}

/// One running episode's state.
#[derive(Clone, Debug)]
pub struct EpisodeCore {
    pub id: u64,
    pub mode: DriverMode,
    pub max_steps: u32,
    /// Steps taken (the step of the next frame).
    pub step: u64,
    pub sim_time: f64,
    pub interventions: u32,
    /// The action applied in the last step, and who chose it.
    pub applied: Vec<f32>,
    pub driver: Driver,
    takeover_until: Option<f64>,
    rng: ChaCha8Rng,
    late_in_a_row: u32,
}

impl EpisodeCore {
    pub fn new(id: u64, mode: DriverMode, max_steps: u32, noise_seed: u64) -> Self {
        EpisodeCore {
            id,
            mode,
            max_steps,
            step: 0,
            sim_time: 0.0,
            interventions: 0,
            applied: Vec::new(),
            driver: Driver::Expert,
            takeover_until: None,
            rng: ChaCha8Rng::seed_from_u64(noise_seed ^ 0x5eed_d1ce),
            late_in_a_row: 0,
        }
    }

    /// Whether the expert has taken over after an intervention.
    pub fn intervening(&self) -> bool {
        self.takeover_until.is_some()
    }

    /// Counts the step's action as on time or late; free-running steps are never late.
    pub fn note_action(&mut self, lockstep: bool, arrived: bool) -> Timeliness {
        if !lockstep || arrived {
            self.late_in_a_row = 0;
            return Timeliness::OnTime;
        }
        self.late_in_a_row += 1;
        if self.late_in_a_row == LATE_IN_A_ROW_WARNING {
            Timeliness::LateWarn
        } else {
            Timeliness::Late
        }
    }

    /// The action to apply and who chose it, from the (sanitised) expert action and the
    /// learner's action if one came (`Some(empty)`: "use your expert"). Clamped to `ranges`.
    pub fn choose(
        &mut self,
        expert: &[f32],
        got: Option<Vec<f32>>,
        ranges: &[ActionSpec],
    ) -> (Vec<f32>, Driver) {
        let (action, driver) = if self.intervening() {
            (expert.to_vec(), Driver::Takeover)
        } else {
            match (self.mode, got) {
                (DriverMode::Expert, _) => (expert.to_vec(), Driver::Expert),
                (_, None) => (expert.to_vec(), Driver::Fallback),
                (_, Some(v)) if v.is_empty() => (expert.to_vec(), Driver::Expert),
                (DriverMode::Policy, Some(v)) => (v, Driver::Policy),
                (DriverMode::Mixed { beta }, Some(v)) => {
                    if self.rng.gen::<f32>() < beta {
                        (expert.to_vec(), Driver::Expert)
                    } else {
                        (v, Driver::Policy)
                    }
                }
            }
        };
        let action = action
            .iter()
            .zip(ranges)
            .map(|(v, s)| v.clamp(s.min, s.max))
            .collect();
        (action, driver)
    }

    /// The simulator applied `action` for one step: advance time, start or end a takeover
    /// (`takeover_s` simulated seconds of expert driving after leaving the course), decide
    /// whether the episode is over.
    pub fn stepped(
        &mut self,
        action: Vec<f32>,
        driver: Driver,
        after: AfterStep,
        takeover_s: f64,
    ) -> StepOutcome {
        self.step += 1;
        self.sim_time += after.dt;
        self.applied = action;
        self.driver = driver;
        let mut intervened = false;
        match self.takeover_until {
            Some(t) if self.sim_time + TIME_EPS >= t => self.takeover_until = None,
            Some(_) => {}
            None if after.off_course => {
                self.interventions += 1;
                self.takeover_until = Some(self.sim_time + takeover_s);
                intervened = true;
            }
            None => {}
        }
        StepOutcome {
            intervened,
            done: after.finished || self.step >= u64::from(self.max_steps),
        }
    }

    /// The simulator failed to step: the episode ends here, its last frame repeating the
    /// state it is in (no step is counted).
    pub fn step_failed(&mut self) -> StepOutcome {
        StepOutcome {
            intervened: false,
            done: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ranges() -> Vec<ActionSpec> {
        vec![ActionSpec {
            name: "steer".into(),
            unit: "1".into(),
            min: -1.0,
            max: 1.0,
        }]
    }

    fn after(off_course: bool) -> AfterStep {
        AfterStep {
            dt: 0.1,
            off_course,
            finished: false,
        }
    }

    #[test]
    fn a_missing_action_is_a_fallback_and_counts_late_only_in_lockstep() {
        let mut c = EpisodeCore::new(1, DriverMode::Policy, 10, 0);
        assert_eq!(c.note_action(true, false), Timeliness::Late);
        assert_eq!(c.note_action(false, false), Timeliness::OnTime);
        let (a, d) = c.choose(&[0.2], None, &ranges());
        assert_eq!((a, d), (vec![0.2], Driver::Fallback));
    }

    #[test]
    fn the_tenth_late_action_in_a_row_warns_once() {
        let mut c = EpisodeCore::new(1, DriverMode::Policy, 100, 0);
        let kinds: Vec<_> = (0..12).map(|_| c.note_action(true, false)).collect();
        assert_eq!(
            kinds.iter().filter(|k| **k == Timeliness::LateWarn).count(),
            1
        );
        assert_eq!(kinds[9], Timeliness::LateWarn);
        assert_eq!(c.note_action(true, true), Timeliness::OnTime);
    }

    #[test]
    fn policy_actions_are_clamped_and_an_empty_one_means_expert() {
        let mut c = EpisodeCore::new(1, DriverMode::Policy, 10, 0);
        assert_eq!(
            c.choose(&[0.1], Some(vec![3.0]), &ranges()),
            (vec![1.0], Driver::Policy)
        );
        assert_eq!(
            c.choose(&[0.1], Some(vec![]), &ranges()),
            (vec![0.1], Driver::Expert)
        );
    }

    #[test]
    fn leaving_the_course_hands_over_for_exactly_takeover_s() {
        let mut c = EpisodeCore::new(1, DriverMode::Policy, 100, 0);
        let o = c.stepped(vec![0.0], Driver::Policy, after(true), 1.0);
        assert!(o.intervened && c.intervening());
        // 0.1 added eleven times falls short of 0.1 + 1.0 by 2e-16: the takeover still ends
        // on the tenth step after the intervention, not the eleventh.
        let mut steps = 0;
        while c.intervening() {
            let (a, d) = c.choose(&[0.0], Some(vec![0.5]), &ranges());
            assert_eq!(d, Driver::Takeover);
            c.stepped(a, d, after(true), 1.0);
            steps += 1;
        }
        assert_eq!(steps, 10);
        assert_eq!(c.interventions, 1);
    }

    #[test]
    fn the_episode_ends_at_max_steps_or_when_finished_or_when_a_step_fails() {
        let mut c = EpisodeCore::new(1, DriverMode::Expert, 2, 0);
        assert!(!c.stepped(vec![0.0], Driver::Expert, after(false), 6.0).done);
        assert!(c.stepped(vec![0.0], Driver::Expert, after(false), 6.0).done);
        let mut c = EpisodeCore::new(2, DriverMode::Expert, 9, 0);
        let fin = AfterStep {
            finished: true,
            ..after(false)
        };
        assert!(c.stepped(vec![0.0], Driver::Expert, fin, 6.0).done);
        let mut c = EpisodeCore::new(3, DriverMode::Expert, 9, 0);
        assert!(c.step_failed().done);
        assert_eq!(c.step, 0);
    }

    #[test]
    fn a_non_finite_expert_goes_out_as_zero_and_in_range() {
        assert_eq!(
            sanitize_expert(&[f32::NAN], &ranges()),
            vec![0.0],
            "NaN becomes 0"
        );
        assert_eq!(sanitize_expert(&[-7.0], &ranges()), vec![-1.0]);
    }

    /// The cases in `bridge/conformance/episodes.json`, which pytest replays against the
    /// Python core too.
    #[test]
    fn conformance_cases() {
        use serde_json::Value;
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../bridge/conformance/episodes.json"
        );
        let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let num = |v: &Value| -> f32 {
            match v {
                Value::String(s) => s.parse::<f32>().unwrap(),
                v => v.as_f64().unwrap() as f32,
            }
        };
        let nums = |v: &Value| -> Vec<f32> { v.as_array().unwrap().iter().map(num).collect() };
        let cases = doc["cases"].as_array().unwrap();
        assert!(cases.len() >= 10);
        for case in cases {
            let name = case["name"].as_str().unwrap();
            let mode: DriverMode = serde_json::from_value(case["mode"].clone()).unwrap();
            let ranges: Vec<ActionSpec> = case["actions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|a| ActionSpec {
                    name: "a".into(),
                    unit: "1".into(),
                    min: num(&a["min"]),
                    max: num(&a["max"]),
                })
                .collect();
            let max_steps = case["max_steps"].as_u64().unwrap() as u32;
            let lockstep = case["lockstep"].as_bool().unwrap();
            let (dt, takeover_s) = (
                case["dt"].as_f64().unwrap(),
                case["takeover_s"].as_f64().unwrap(),
            );
            let mut core = EpisodeCore::new(1, mode, max_steps, 0);
            let mut ended = false;
            let mut n = 0;
            for step in case["steps"].as_array().unwrap() {
                for _ in 0..step.get("repeat").and_then(Value::as_u64).unwrap_or(1) {
                    n += 1;
                    let at = format!("{name}, step {n}");
                    assert!(!ended, "{at}: the episode had already ended");
                    let flag = |k: &str| step.get(k).and_then(Value::as_bool).unwrap_or(false);
                    let expert = sanitize_expert(&nums(&step["expert"]), &ranges);
                    let got = step["action"].as_array().map(|_| nums(&step["action"]));
                    let late = core.note_action(lockstep, got.is_some());
                    let (action, driver) = core.choose(&expert, got, &ranges);
                    let outcome = if flag("step_fails") {
                        core.step_failed()
                    } else {
                        let after = AfterStep {
                            dt,
                            off_course: flag("off_course"),
                            finished: flag("finished"),
                        };
                        core.stepped(action, driver, after, takeover_s)
                    };
                    ended = outcome.done;
                    let e = &step["expect"];
                    if let Some(v) = e.get("expert_sent") {
                        assert_eq!(expert, nums(v), "{at}: expert_sent");
                    }
                    if let Some(v) = e.get("late") {
                        let want = match v.as_str().unwrap() {
                            "on_time" => Timeliness::OnTime,
                            "late" => Timeliness::Late,
                            "warn" => Timeliness::LateWarn,
                            o => panic!("{at}: unknown late {o}"),
                        };
                        assert_eq!(late, want, "{at}: late");
                    }
                    if let Some(v) = e.get("driver") {
                        let want: Driver = serde_json::from_value(v.clone()).unwrap();
                        assert_eq!(core.driver, want, "{at}: driver");
                    }
                    if let Some(v) = e.get("applied") {
                        assert_eq!(core.applied, nums(v), "{at}: applied");
                    }
                    if let Some(v) = e.get("intervening") {
                        assert_eq!(
                            core.intervening(),
                            v.as_bool().unwrap(),
                            "{at}: intervening"
                        );
                    }
                    if let Some(v) = e.get("interventions") {
                        assert_eq!(u64::from(core.interventions), v.as_u64().unwrap(), "{at}");
                    }
                    if let Some(v) = e.get("step") {
                        assert_eq!(core.step, v.as_u64().unwrap(), "{at}: step");
                    }
                    if let Some(v) = e.get("done") {
                        assert_eq!(outcome.done, v.as_bool().unwrap(), "{at}: done");
                    }
                }
            }
        }
    }
}
