//! Paired comparisons of the setups (issue: results with power). Every setup is evaluated on the
//! same seeds, routes and start states, so the unit of comparison is one (seed, route) episode
//! and two setups are compared on the units they share. Intervals come from a hierarchical
//! bootstrap: resample seeds (each seed trained its own policies), then routes within each drawn
//! seed; percentiles 2.5 and 97.5 of the resampled statistic.

use crate::experiment::evaluation::Results;
use bridge::wire::Family;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The setup whose effect is measured, and the two ends of the gap it should close.
pub const SUBJECT: &str = "equivariant";
pub const LOWER: &str = "center";
pub const UPPER: &str = "all-cameras";

/// The in-distribution row, compared with center too: it isolates what out-of-distribution
/// maps lose.
pub const IN_DIST: &str = "equivariant-in-dist";

/// What a paired difference measures, per episode.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, PartialOrd, Ord, Default)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Mean cross-track error while the policy drives, m.
    #[default]
    Cte,
    /// Interventions in the episode.
    Interventions,
    /// Mean horizontal distance to the reference path while the policy drives, m, from the
    /// episode's trajectory (every `trajectory_stride`-th step; every step in the presets): in
    /// flight the part of the cross-track error that is not vertical, on the ground all of it.
    Lateral,
}

impl Metric {
    /// Every metric, in the order the report lists them.
    pub const ALL: [Self; 3] = [Self::Cte, Self::Interventions, Self::Lateral];

    /// The name on a command line and in `results.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Cte => "cte",
            Self::Interventions => "interventions",
            Self::Lateral => "lateral",
        }
    }

    /// What a value of it measures, with its unit, as tables head it.
    pub fn label(self) -> &'static str {
        match self {
            Self::Cte => "cross-track error (m)",
            Self::Interventions => "interventions per episode",
            Self::Lateral => "horizontal distance (m)",
        }
    }
}

impl std::str::FromStr for Metric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|m| m.as_str()).collect();
                format!("unknown metric {s:?} (expected {})", names.join(", "))
            })
    }
}

/// `subject − other` in the mean of `metric` over shared episodes; negative: `subject` stays
/// closer to the path (or is taken over less often).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PairedDifference {
    /// Cross-track error in results written before the field existed.
    #[serde(default)]
    pub metric: Metric,
    pub family: Family,
    pub iteration: u32,
    pub subject: String,
    pub other: String,
    pub seeds: usize,
    pub episodes: usize,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

impl PairedDifference {
    /// The interval excludes zero.
    pub fn separated(&self) -> bool {
        self.lo > 0.0 || self.hi < 0.0
    }
}

/// Share of the `center → all-cameras` CTE gap that `equivariant` closes:
/// `(cte_center − cte_equivariant) / (cte_center − cte_all)`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct GapClosed {
    /// The gap's upper end: [`UPPER`] (the measure), or the expert's own row (what
    /// every setup imitates; where all-cameras is no better than center, the only gap left).
    #[serde(default = "upper_default")]
    pub upper: String,
    pub family: Family,
    pub iteration: u32,
    pub seeds: usize,
    pub episodes: usize,
    pub share: f64,
    pub lo: f64,
    pub hi: f64,
    /// Resamples where the gap was not positive (the share is undefined there); left out.
    pub undefined_resamples: usize,
}

fn upper_default() -> String {
    UPPER.to_string()
}

/// Everything [`compute`] finds, written into `results.json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Default)]
pub struct Statistics {
    pub resamples: usize,
    pub paired: Vec<PairedDifference>,
    pub gap_closed: Vec<GapClosed>,
}

/// `(seed, route)` → that episode's value of a metric, per `(family, setup, iteration)`.
type Units = BTreeMap<(u64, u64), f64>;

fn units(results: &Results, metric: Metric) -> BTreeMap<(Family, String, u32), Units> {
    let mut out: BTreeMap<(Family, String, u32), Units> = BTreeMap::new();
    for r in &results.rows {
        let u = out
            .entry((r.family, r.setup.clone(), r.iteration))
            .or_default();
        for e in &r.episodes {
            let v = match metric {
                Metric::Cte => Some(e.mean_cte_m),
                Metric::Interventions => Some(f64::from(e.interventions)),
                Metric::Lateral => lateral_error(&e.trajectory),
            };
            if let Some(v) = v {
                u.insert((r.seed, e.seed), v);
            }
        }
    }
    out
}

/// The mean horizontal distance between the vehicle and its reference point over the points of
/// `trajectory` where the policy drove; `None` without such points.
fn lateral_error(trajectory: &[crate::rollout::simpool::TrajPoint]) -> Option<f64> {
    let (sum, n) =
        trajectory
            .iter()
            .filter(|p| !p.intervening)
            .fold((0.0, 0usize), |(sum, n), p| {
                (
                    sum + f64::from(p.x - p.ref_x).hypot(f64::from(p.y - p.ref_y)),
                    n + 1,
                )
            });
    (n > 0).then(|| sum / n as f64)
}

/// The units all of `sets` share, grouped by seed: `[(seed, [route, ...]), ...]`.
fn shared(sets: &[&Units]) -> Vec<(u64, Vec<u64>)> {
    let mut by_seed: BTreeMap<u64, Vec<u64>> = BTreeMap::new();
    if let Some(first) = sets.first() {
        for &(s, r) in first.keys() {
            if sets.iter().all(|u| u.contains_key(&(s, r))) {
                by_seed.entry(s).or_default().push(r);
            }
        }
    }
    by_seed.into_iter().collect()
}

/// Every unit of `groups`, once: the point estimate's sample.
fn flatten(groups: &[(u64, Vec<u64>)]) -> Vec<(u64, u64)> {
    groups
        .iter()
        .flat_map(|(s, rs)| rs.iter().map(move |r| (*s, *r)))
        .collect()
}

/// Draws one hierarchical resample of `groups`: the units' `(seed, route)` keys.
fn resample(groups: &[(u64, Vec<u64>)], rng: &mut ChaCha8Rng) -> Vec<(u64, u64)> {
    let mut out = Vec::new();
    for _ in 0..groups.len() {
        let (seed, routes) = &groups[rng.gen_range(0..groups.len())];
        for _ in 0..routes.len() {
            out.push((*seed, routes[rng.gen_range(0..routes.len())]));
        }
    }
    out
}

/// The 95 % percentile interval of bootstrap `draws` (NaN bounds when there are none).
fn interval(mut draws: Vec<f64>) -> (f64, f64) {
    draws.sort_by(f64::total_cmp);
    (percentile(&draws, 0.025), percentile(&draws, 0.975))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = (p * (sorted.len() - 1) as f64).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

fn mean_over(u: &Units, keys: &[(u64, u64)]) -> f64 {
    keys.iter().map(|k| u[k]).sum::<f64>() / keys.len().max(1) as f64
}

/// Paired differences of [`SUBJECT`] against every other setup (and of [`IN_DIST`] against
/// center), in cross-track error then in interventions, and the gap it closes in cross-track
/// error, per family and DAgger iteration; `resamples` bootstrap draws from a ChaCha stream of
/// `seed`.
pub fn compute(results: &Results, resamples: usize, seed: u64) -> Statistics {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats = Statistics {
        resamples,
        ..Statistics::default()
    };
    for metric in [Metric::Cte, Metric::Interventions] {
        let all = units(results, metric);
        for ((family, subject, it), su) in &all {
            if subject != SUBJECT && subject != IN_DIST {
                continue;
            }
            for ((f, other, i), u) in &all {
                let wanted = if subject == SUBJECT {
                    other != SUBJECT
                } else {
                    other == LOWER
                };
                if f != family || i != it || !wanted {
                    continue;
                }
                if let Some(d) = paired(su, u, resamples, &mut rng) {
                    stats.paired.push(PairedDifference {
                        metric,
                        family: *family,
                        iteration: *it,
                        subject: subject.clone(),
                        other: other.clone(),
                        ..d
                    });
                }
            }
        }
    }
    let all = units(results, Metric::Cte);
    for ((family, subject, it), su) in &all {
        if subject != SUBJECT {
            continue;
        }
        for upper in [UPPER, crate::experiment::keys::EXPERT_ROW] {
            if let Some(g) = gap_closed(&all, su, (*family, *it, upper), resamples, &mut rng) {
                stats.gap_closed.push(g);
            }
        }
    }
    stats
}

/// One setup of two runs on the same draw (seeds, routes, pushes): `run − baseline`, paired per
/// (seed, route) episode, with each run's mean over the episodes they share.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct AcrossRuns {
    /// `subject` and `other` are both the setup's name.
    pub difference: PairedDifference,
    pub baseline_mean: f64,
    pub run_mean: f64,
}

/// Every `(family, setup, iteration)` evaluated in both `baseline` and `run`, compared in
/// `metric` on the episodes both have (a config change compared on the same draw: only what it
/// changed should move, and by how much is what this measures); `resamples` bootstrap draws from
/// a ChaCha stream of `seed`.
pub fn across_runs(
    baseline: &Results,
    run: &Results,
    metric: Metric,
    resamples: usize,
    seed: u64,
) -> Vec<AcrossRuns> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let base = units(baseline, metric);
    let mut out = Vec::new();
    for ((family, setup, it), ru) in units(run, metric) {
        let Some(bu) = base.get(&(family, setup.clone(), it)) else {
            continue;
        };
        let Some(d) = paired(&ru, bu, resamples, &mut rng) else {
            continue;
        };
        let keys = flatten(&shared(&[&ru, bu]));
        out.push(AcrossRuns {
            baseline_mean: mean_over(bu, &keys),
            run_mean: mean_over(&ru, &keys),
            difference: PairedDifference {
                metric,
                family,
                iteration: it,
                subject: setup.clone(),
                other: setup,
                ..d
            },
        });
    }
    out
}

/// `subject − other` over their shared units (family, names and metric left for the caller).
fn paired(
    subject: &Units,
    other: &Units,
    resamples: usize,
    rng: &mut ChaCha8Rng,
) -> Option<PairedDifference> {
    let groups = shared(&[subject, other]);
    let n: usize = groups.iter().map(|g| g.1.len()).sum();
    if n == 0 {
        return None;
    }
    let diff = |k: &[(u64, u64)]| mean_over(subject, k) - mean_over(other, k);
    let draws: Vec<f64> = (0..resamples)
        .map(|_| diff(&resample(&groups, rng)))
        .collect();
    let (lo, hi) = interval(draws);
    Some(PairedDifference {
        metric: Metric::Cte,
        family: Family::Ground,
        iteration: 0,
        subject: String::new(),
        other: String::new(),
        seeds: groups.len(),
        episodes: n,
        mean: diff(&flatten(&groups)),
        lo,
        hi,
    })
}

/// The share of the center → `upper` gap `subject` closes at iteration `it` of `family`.
fn gap_closed(
    all: &BTreeMap<(Family, String, u32), Units>,
    subject: &Units,
    (family, it, upper_name): (Family, u32, &str),
    resamples: usize,
    rng: &mut ChaCha8Rng,
) -> Option<GapClosed> {
    let lower = all.get(&(family, LOWER.to_string(), it))?;
    let upper = all.get(&(family, upper_name.to_string(), it))?;
    let groups = shared(&[subject, lower, upper]);
    let n: usize = groups.iter().map(|g| g.1.len()).sum();
    if n == 0 {
        return None;
    }
    let share = |k: &[(u64, u64)]| {
        let (c, e, a) = (
            mean_over(lower, k),
            mean_over(subject, k),
            mean_over(upper, k),
        );
        (c - a > 0.0).then(|| (c - e) / (c - a))
    };
    let mut undefined = 0;
    let draws: Vec<f64> = (0..resamples)
        .filter_map(|_| {
            let v = share(&resample(&groups, rng));
            undefined += usize::from(v.is_none());
            v
        })
        .collect();
    let (lo, hi) = interval(draws);
    Some(GapClosed {
        upper: upper_name.to_string(),
        family,
        iteration: it,
        seeds: groups.len(),
        episodes: n,
        share: share(&flatten(&groups)).unwrap_or(f64::NAN),
        lo,
        hi,
        undefined_resamples: undefined,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::experiment::config::ExperimentConfig;
    use crate::experiment::evaluation::EvalRow;
    use crate::rollout::simpool::EpisodeOutcome;

    /// A ground row of `setup`, one 10-step episode per value of `ctes`.
    pub(crate) fn row(setup: &str, seed: u64, ctes: &[f64]) -> EvalRow {
        let eps: Vec<EpisodeOutcome> = ctes
            .iter()
            .enumerate()
            .map(|(r, &c)| EpisodeOutcome {
                key: format!("eval/{r}"),
                sim_id: "s".into(),
                seed: 100 + r as u64,
                steps: 10,
                sim_time_s: 1.0,
                interventions: 0,
                mean_cte_m: c,
                autonomy_pct: 100.0,
                fallback_steps: 0,
                takeover_s: 6.0,
                trajectory: Vec::new(),
            })
            .collect();
        EvalRow::from_outcomes(Family::Ground, setup, seed, 0, &eps, 0.0)
    }

    pub(crate) fn results(rows: Vec<EvalRow>) -> Results {
        Results {
            name: "t".into(),
            config: ExperimentConfig::default(),
            rows,
            param_changes: Vec::new(),
            quarantined: Vec::new(),
            map_transfer: Vec::new(),
        }
    }

    #[test]
    fn a_constant_paired_difference_has_a_zero_width_interval() {
        // Equivariant is 0.1 m better than center on every episode, whatever the route's
        // difficulty: the paired interval is exactly [-0.1, -0.1].
        let mut rows = Vec::new();
        for seed in 0..4 {
            let base: Vec<f64> = (0..5)
                .map(|r| 0.3 + 0.2 * r as f64 + 0.05 * seed as f64)
                .collect();
            rows.push(row("center", seed, &base));
            rows.push(row(
                "equivariant",
                seed,
                &base.iter().map(|c| c - 0.1).collect::<Vec<_>>(),
            ));
            rows.push(row(
                "all-cameras",
                seed,
                &base.iter().map(|c| c - 0.2).collect::<Vec<_>>(),
            ));
            rows.push(row(
                "expert",
                seed,
                &base.iter().map(|c| c - 0.25).collect::<Vec<_>>(),
            ));
        }
        let s = compute(&results(rows), 500, 1);
        let d = s.paired.iter().find(|p| p.other == "center").unwrap();
        assert_eq!((d.seeds, d.episodes), (4, 20));
        assert!(
            (d.mean + 0.1).abs() < 1e-12 && (d.lo + 0.1).abs() < 1e-9 && (d.hi + 0.1).abs() < 1e-9
        );
        assert!(d.separated());
        let g = &s.gap_closed[0];
        assert_eq!(g.upper, "all-cameras");
        assert!(
            (g.share - 0.5).abs() < 1e-9 && (g.lo - 0.5).abs() < 1e-9,
            "{g:?}"
        );
        assert_eq!(g.undefined_resamples, 0);
        // The gap to the expert's own row: 0.1 of 0.25.
        let g = &s.gap_closed[1];
        assert_eq!(g.upper, "expert");
        assert!((g.share - 0.4).abs() < 1e-9, "{g:?}");
    }

    #[test]
    fn noise_without_effect_straddles_zero_and_only_shared_units_count() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut rows = Vec::new();
        for seed in 0..5 {
            let c: Vec<f64> = (0..8).map(|_| rng.gen_range(0.2..0.6)).collect();
            let e: Vec<f64> = (0..8).map(|_| rng.gen_range(0.2..0.6)).collect();
            rows.push(row("center", seed, &c));
            rows.push(row("equivariant", seed, &e));
        }
        // A setup evaluated on fewer routes is compared on those only.
        rows.push(row("noise-0.1", 0, &[0.4, 0.4]));
        let s = compute(&results(rows), 2000, 2);
        let d = s.paired.iter().find(|p| p.other == "center").unwrap();
        assert!(d.lo < 0.0 && d.hi > 0.0, "{d:?}");
        assert!(!d.separated());
        let n = s.paired.iter().find(|p| p.other == "noise-0.1").unwrap();
        assert_eq!((n.seeds, n.episodes), (1, 2));
        // No all-cameras rows: no gap to close.
        assert!(s.gap_closed.is_empty());
    }

    #[test]
    fn two_runs_are_compared_setup_by_setup_on_the_episodes_they_share() {
        let base: Vec<EvalRow> = (0..3)
            .flat_map(|seed| {
                [
                    row("center", seed, &[0.4, 0.5, 0.6]),
                    row("equivariant", seed, &[0.3, 0.2, 0.4]),
                ]
            })
            .collect();
        let mut run = base.clone();
        // The run changed the equivariant rows only: 0.05 m closer on every episode, and it
        // has an extra setup and a route the baseline lacks.
        for r in run.iter_mut().filter(|r| r.setup == "equivariant") {
            for e in &mut r.episodes {
                e.mean_cte_m -= 0.05;
            }
        }
        run.push(row("all-cameras", 0, &[0.1, 0.1, 0.1]));
        let mut elsewhere = run[1].episodes[0].clone();
        elsewhere.seed = 999;
        elsewhere.mean_cte_m = 5.0;
        run[1].episodes.push(elsewhere);
        let c = across_runs(&results(base), &results(run), Metric::Cte, 400, 3);
        assert_eq!(c.len(), 2, "only the setups both runs have");
        let eq = c
            .iter()
            .find(|a| a.difference.subject == "equivariant")
            .unwrap();
        assert_eq!((eq.difference.seeds, eq.difference.episodes), (3, 9));
        assert!((eq.difference.mean + 0.05).abs() < 1e-12, "{eq:?}");
        assert!((eq.difference.lo + 0.05).abs() < 1e-9 && (eq.difference.hi + 0.05).abs() < 1e-9);
        assert!((eq.baseline_mean - 0.3).abs() < 1e-12 && (eq.run_mean - 0.25).abs() < 1e-12);
        let center = c.iter().find(|a| a.difference.subject == "center").unwrap();
        assert!(center.difference.mean.abs() < 1e-12 && !center.difference.separated());
    }

    #[test]
    fn the_lateral_metric_reads_the_trajectory_where_the_policy_drove() {
        use crate::rollout::simpool::TrajPoint;
        let at = |dx: f32, dy: f32, intervening: bool| TrajPoint {
            x: 10.0 + dx,
            y: 5.0 + dy,
            ref_x: 10.0,
            ref_y: 5.0,
            intervening,
        };
        let mut r = row("equivariant", 0, &[0.9, 0.9]);
        r.episodes[0].trajectory =
            vec![at(0.3, 0.4, false), at(0.0, 0.1, false), at(9.0, 9.0, true)];
        let u = units(&results(vec![r]), Metric::Lateral);
        let u = &u[&(Family::Ground, "equivariant".to_string(), 0)];
        // (0.5 + 0.1) / 2; the episode without a trajectory has no value.
        assert_eq!(u.len(), 1);
        assert!((u[&(0, 100)] - 0.3).abs() < 1e-6, "{u:?}");
    }

    #[test]
    fn interventions_are_paired_too_and_the_in_distribution_row_meets_center() {
        let with = |setup: &str, seed: u64, n: u32| {
            let mut r = row(setup, seed, &[0.3, 0.4, 0.5]);
            for (k, e) in r.episodes.iter_mut().enumerate() {
                e.interventions = n + k as u32;
            }
            r
        };
        let mut rows = Vec::new();
        for seed in 0..3 {
            rows.push(with("center", seed, 3));
            rows.push(with("equivariant", seed, 2));
            rows.push(with("all-cameras", seed, 1));
            rows.push(with(IN_DIST, seed, 0));
        }
        let s = compute(&results(rows), 300, 4);
        let find = |subject: &str, other: &str, m: Metric| {
            s.paired
                .iter()
                .find(|p| p.subject == subject && p.other == other && p.metric == m)
                .cloned()
        };
        let d = find(SUBJECT, LOWER, Metric::Interventions).expect("interventions row");
        assert!(
            (d.mean + 1.0).abs() < 1e-12 && (d.lo + 1.0).abs() < 1e-9 && (d.hi + 1.0).abs() < 1e-9
        );
        let c = find(SUBJECT, LOWER, Metric::Cte).expect("cte row");
        assert!(c.mean.abs() < 1e-12 && !c.separated());
        let i = find(IN_DIST, LOWER, Metric::Interventions).expect("in-dist against center");
        assert!((i.mean + 3.0).abs() < 1e-12 && i.separated());
        assert!(
            find(IN_DIST, UPPER, Metric::Cte).is_none(),
            "in-dist meets center only"
        );
        // The subject against the in-distribution row is kept, as before.
        assert!(find(SUBJECT, IN_DIST, Metric::Cte).is_some());
    }
}
