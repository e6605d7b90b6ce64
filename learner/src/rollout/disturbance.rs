//! Pushes on the policy's actions during evaluation, the same for every setup, so that held-out
//! episodes test recovery and not only tracking.
//!
//! Undisturbed, a policy that starts on the path and tracks it well never meets the off-path
//! states that side cameras (real or predicted) teach it to leave: the comparison the method is
//! about then rests on rare accidents. A push is a disturbance at the actuators, as a gust or a
//! pothole would be, applied by the learner so that it works with any simulator on the bridge.

use bridge::wire::ActionSpec;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// When and how hard the actions are pushed. `interval_s = 0` turns pushes off.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Disturbance {
    /// One push in every window of this many simulated seconds, at a seeded moment in it.
    pub interval_s: f32,
    /// How long a push lasts, simulated seconds (at most `interval_s`).
    pub duration_s: f32,
    /// Added to the pushed action, as a share of its half-range (`(max − min) / 2`), with a
    /// seeded sign; the sum is clamped to the action's range.
    pub magnitude: f32,
    /// Mixed with each episode's route seed, so every setup meets the same pushes on a route.
    pub seed: u64,
}

impl Default for Disturbance {
    fn default() -> Self {
        Disturbance {
            interval_s: 0.0,
            duration_s: 0.5,
            magnitude: 0.3,
            seed: 0,
        }
    }
}

/// A push in progress: which action, by how much (in the action's units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Push {
    pub action: usize,
    pub delta: f32,
}

impl Disturbance {
    pub fn enabled(&self) -> bool {
        self.interval_s > 0.0 && self.duration_s > 0.0 && self.magnitude != 0.0
    }

    /// Checks the ranges (`what` names the config section in the message).
    pub fn validate(&self, what: &str) -> Result<(), String> {
        let finite = [self.interval_s, self.duration_s, self.magnitude]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.interval_s < 0.0 || self.duration_s < 0.0 {
            return Err(format!(
                "{what}: interval_s, duration_s must be finite and ≥ 0, magnitude finite"
            ));
        }
        if self.enabled() && self.duration_s > self.interval_s {
            return Err(format!(
                "{what}: duration_s {} exceeds interval_s {}",
                self.duration_s, self.interval_s
            ));
        }
        if !(0.0..=2.0).contains(&self.magnitude.abs()) {
            return Err(format!(
                "{what}: |magnitude| must be at most 2 (the full range)"
            ));
        }
        Ok(())
    }

    /// The push acting at `step` of an episode on route `route` (`dt` simulated s per step), if
    /// any. Stateless: the same arguments give the same push, whichever setup drives, and a
    /// re-queued episode meets the same pushes again.
    pub fn push(&self, route: u64, step: u64, dt: f32, actions: &[ActionSpec]) -> Option<Push> {
        if !self.enabled() || actions.is_empty() || dt.is_nan() || dt <= 0.0 {
            return None;
        }
        let t = step as f64 * dt as f64;
        let window = (t / self.interval_s as f64).floor();
        let into = t - window * self.interval_s as f64;
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.seed ^ route.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (window as u64).rotate_left(32),
        );
        let slack = (self.interval_s - self.duration_s).max(0.0) as f64;
        let start = rng.gen::<f64>() * slack;
        let action = rng.gen_range(0..actions.len());
        let sign = if rng.gen::<bool>() { 1.0 } else { -1.0 };
        if into < start || into >= start + self.duration_s as f64 {
            return None;
        }
        let a = &actions[action];
        Some(Push {
            action,
            delta: sign * self.magnitude * 0.5 * (a.max - a.min),
        })
    }
}

/// Adds `push` to `values`, clamped to the pushed action's range.
pub fn apply(values: &mut [f32], push: Push, actions: &[ActionSpec]) {
    if let (Some(v), Some(a)) = (values.get_mut(push.action), actions.get(push.action)) {
        *v = (*v + push.delta).clamp(a.min, a.max);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steering() -> Vec<ActionSpec> {
        vec![ActionSpec {
            name: "steering".into(),
            unit: "normalized".into(),
            min: -1.0,
            max: 1.0,
        }]
    }

    fn every_4s() -> Disturbance {
        Disturbance {
            interval_s: 4.0,
            duration_s: 0.5,
            magnitude: 0.3,
            seed: 5,
        }
    }

    #[test]
    fn one_push_of_the_stated_length_per_window() {
        let d = every_4s();
        let a = steering();
        // 60 s at 0.1 s per step: 15 windows, 5 steps pushed in each.
        let pushed: Vec<u64> = (0..600)
            .filter(|&s| d.push(211, s, 0.1, &a).is_some())
            .collect();
        assert_eq!(pushed.len(), 15 * 5, "{pushed:?}");
        for w in 0..15u64 {
            let inside: Vec<u64> = pushed
                .iter()
                .copied()
                .filter(|s| (w * 40..(w + 1) * 40).contains(s))
                .collect();
            assert_eq!(inside.len(), 5, "window {w}: {inside:?}");
            assert_eq!(
                inside[4] - inside[0],
                4,
                "window {w} is not one run: {inside:?}"
            );
        }
        for s in &pushed {
            let p = d.push(211, *s, 0.1, &a).expect("pushed");
            assert!((p.delta.abs() - 0.3).abs() < 1e-6);
        }
    }

    #[test]
    fn routes_differ_and_repeat() {
        let (d, a) = (every_4s(), steering());
        let on =
            |route| -> Vec<Option<Push>> { (0..400).map(|s| d.push(route, s, 0.1, &a)).collect() };
        assert_eq!(on(212), on(212));
        assert_ne!(on(212), on(213));
        let off = Disturbance::default();
        assert!((0..400).all(|s| off.push(212, s, 0.1, &a).is_none()));
    }

    #[test]
    fn both_signs_and_every_action_are_pushed() {
        let d = every_4s();
        let mut a = steering();
        a.push(ActionSpec {
            name: "dz".into(),
            unit: "m/s".into(),
            min: -2.0,
            max: 2.0,
        });
        let pushes: Vec<Push> = (0..20_000).filter_map(|s| d.push(7, s, 0.1, &a)).collect();
        for (action, half) in [(0, 1.0), (1, 2.0)] {
            for sign in [1.0f32, -1.0] {
                assert!(pushes
                    .iter()
                    .any(|p| p.action == action && (p.delta - sign * 0.3 * half).abs() < 1e-6));
            }
        }
    }

    #[test]
    fn applied_pushes_stay_in_range_and_bad_settings_are_refused() {
        let a = steering();
        let mut v = vec![0.9];
        apply(
            &mut v,
            Push {
                action: 0,
                delta: 0.3,
            },
            &a,
        );
        assert_eq!(v, vec![1.0]);
        apply(
            &mut v,
            Push {
                action: 3,
                delta: 0.3,
            },
            &a,
        );
        assert_eq!(v, vec![1.0]);
        assert!(every_4s().validate("eval.disturbance").is_ok());
        let long = Disturbance {
            duration_s: 5.0,
            ..every_4s()
        };
        assert!(long.validate("eval.disturbance").is_err());
        let nan = Disturbance {
            magnitude: f32::NAN,
            ..every_4s()
        };
        assert!(nan.validate("eval.disturbance").is_err());
    }
}
