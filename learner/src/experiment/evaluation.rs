//! Evaluation rows (one per family, setup, seed and DAgger iteration) and their aggregation
//! over seeds: mean ± 95% confidence interval (Student's t).

use crate::experiment::config::ExperimentConfig;
use crate::rollout::simpool::{autonomy_pct, EpisodeOutcome};
use bridge::wire::Family;
use serde::{Deserialize, Serialize};

/// Metrics of one policy on the held-out routes.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalRow {
    pub family: Family,
    pub setup: String,
    pub seed: u64,
    pub iteration: u32,
    /// Mean over episodes of the per-episode mean |cross-track error|, m.
    pub mean_cte_m: f64,
    /// Interventions summed over the held-out episodes.
    pub interventions: u32,
    /// Autonomy over all held-out driving, %.
    pub autonomy_pct: f64,
    pub policy_train_s: f64,
    pub episodes: Vec<EpisodeOutcome>,
}

impl EvalRow {
    /// Interventions per minute of simulated held-out driving.
    pub fn interventions_per_min(&self) -> f64 {
        let minutes = self.episodes.iter().map(|e| e.sim_time_s).sum::<f64>() / 60.0;
        if minutes > 0.0 {
            self.interventions as f64 / minutes
        } else {
            0.0
        }
    }

    /// Steps of the held-out episodes the expert drove because the policy's action missed
    /// the simulator's deadline, and all steps.
    pub fn fallback_steps(&self) -> (u64, u64) {
        let fallback = self.episodes.iter().map(|e| e.fallback_steps).sum();
        (fallback, self.episodes.iter().map(|e| e.steps).sum())
    }

    pub fn from_outcomes(
        family: Family,
        setup: &str,
        seed: u64,
        iteration: u32,
        eps: &[EpisodeOutcome],
        train_s: f64,
    ) -> Self {
        let n = eps.len().max(1) as f64;
        let interventions: u32 = eps.iter().map(|e| e.interventions).sum();
        let elapsed: f64 = eps.iter().map(|e| e.sim_time_s).sum::<f64>().max(1e-9);
        // Each simulator declares its own takeover; the driving lost to it is summed over episodes.
        let taken: f64 = eps
            .iter()
            .map(|e| e.interventions as f64 * e.takeover_s)
            .sum();
        EvalRow {
            family,
            setup: setup.to_string(),
            seed,
            iteration,
            mean_cte_m: eps.iter().map(|e| e.mean_cte_m).sum::<f64>() / n,
            interventions,
            autonomy_pct: autonomy_pct(taken, elapsed),
            policy_train_s: train_s,
            episodes: eps.to_vec(),
        }
    }
}

/// A live-parameter change and where it took effect.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ParamChangeRecord {
    pub name: String,
    pub value: String,
    pub applied_at: String,
    pub elapsed_s: f64,
}

/// Everything `results.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Results {
    pub name: String,
    pub config: ExperimentConfig,
    pub rows: Vec<EvalRow>,
    pub param_changes: Vec<ParamChangeRecord>,
    /// Simulators the run stopped using, and why.
    #[serde(default)]
    pub quarantined: Vec<crate::rollout::simpool::Quarantined>,
}

/// Mean and 95% half-interval of `xs` (0 for a single value).
pub fn mean_ci(xs: &[f64]) -> (f64, f64) {
    let n = xs.len();
    if n == 0 {
        return (f64::NAN, 0.0);
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    // Two-sided 97.5% quantiles of Student's t for 1..=30 degrees of freedom.
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    let t = T.get(n - 2).copied().unwrap_or(1.96);
    (mean, t * (var / n as f64).sqrt())
}

/// One aggregated table cell set.
#[derive(Clone, Debug, Serialize)]
pub struct Aggregate {
    pub setup: String,
    pub iteration: u32,
    pub seeds: usize,
    pub cte: (f64, f64),
    pub interventions: (f64, f64),
    /// Interventions per minute of held-out driving (the totals depend on the routes' length).
    pub interventions_per_min: (f64, f64),
    pub autonomy: (f64, f64),
}

/// Aggregates rows of `family` per setup and iteration, in the configured setup order.
pub fn aggregate(results: &Results, family: Family) -> Vec<Aggregate> {
    let mut setups: Vec<String> = results
        .config
        .setups
        .iter()
        .map(|s| s.to_string())
        .collect();
    for r in &results.rows {
        if !setups.contains(&r.setup) {
            setups.push(r.setup.clone());
        }
    }
    let mut out = Vec::new();
    for s in setups {
        let mut its: Vec<u32> = results
            .rows
            .iter()
            .filter(|r| r.family == family && r.setup == s)
            .map(|r| r.iteration)
            .collect();
        its.sort_unstable();
        its.dedup();
        for it in its {
            let rows: Vec<&EvalRow> = results
                .rows
                .iter()
                .filter(|r| r.family == family && r.setup == s && r.iteration == it)
                .collect();
            let f =
                |g: fn(&EvalRow) -> f64| mean_ci(&rows.iter().map(|r| g(r)).collect::<Vec<_>>());
            out.push(Aggregate {
                setup: s.clone(),
                iteration: it,
                seeds: rows.len(),
                cte: f(|r| r.mean_cte_m),
                interventions: f(|r| r.interventions as f64),
                interventions_per_min: f(EvalRow::interventions_per_min),
                autonomy: f(|r| r.autonomy_pct),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_interval() {
        let (m, h) = mean_ci(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12);
        // sd = 1, n = 3: 4.303 / sqrt(3).
        assert!((h - 4.303 / 3f64.sqrt()).abs() < 1e-9);
        assert_eq!(mean_ci(&[5.0]), (5.0, 0.0));
    }

    fn episode(cte: f64, interventions: u32, takeover_s: f64, sim_time_s: f64) -> EpisodeOutcome {
        EpisodeOutcome {
            key: "k".into(),
            sim_id: "s".into(),
            seed: 101,
            steps: 100,
            sim_time_s,
            interventions,
            mean_cte_m: cte,
            autonomy_pct: 0.0,
            fallback_steps: 0,
            takeover_s,
            trajectory: Vec::new(),
        }
    }

    /// Autonomy counts each simulator's own takeover: 2 × 6 s and 1 × 2 s lost in 100 s.
    #[test]
    fn autonomy_uses_each_simulators_takeover() {
        let eps = [episode(0.2, 2, 6.0, 60.0), episode(0.4, 1, 2.0, 40.0)];
        let row = EvalRow::from_outcomes(Family::Ground, "center", 0, 0, &eps, 1.0);
        assert!(
            (row.autonomy_pct - 86.0).abs() < 1e-9,
            "{}",
            row.autonomy_pct
        );
        assert_eq!(row.interventions, 3);
        assert!((row.mean_cte_m - 0.3).abs() < 1e-12);
        assert!((row.interventions_per_min() - 1.8).abs() < 1e-9);
        // More takeover than driving is no autonomy, not negative autonomy.
        assert_eq!(autonomy_pct(200.0, 100.0), 0.0);
    }

    /// The report's cells over two seeds: mean and Student's t half-interval (t = 12.706).
    #[test]
    fn aggregates_over_seeds_give_mean_and_interval() {
        let config = ExperimentConfig {
            setups: vec![crate::train::setups::Setup::Center],
            ..ExperimentConfig::default()
        };
        let rows = [0.2, 0.4]
            .iter()
            .enumerate()
            .map(|(seed, &c)| {
                EvalRow::from_outcomes(
                    Family::Ground,
                    "center",
                    seed as u64,
                    0,
                    &[episode(c, seed as u32, 6.0, 60.0)],
                    1.0,
                )
            })
            .collect();
        let results = Results {
            name: "t".into(),
            config,
            rows,
            param_changes: Vec::new(),
            quarantined: Vec::new(),
        };
        let agg = aggregate(&results, Family::Ground);
        assert_eq!(agg.len(), 1);
        let a = &agg[0];
        assert_eq!((a.setup.as_str(), a.seeds), ("center", 2));
        // sd of {0.2, 0.4} = 0.1414; half = 12.706 · 0.1414 / √2 = 1.2706.
        assert!(
            (a.cte.0 - 0.3).abs() < 1e-12 && (a.cte.1 - 1.2706).abs() < 1e-9,
            "{:?}",
            a.cte
        );
        assert!((a.interventions.0 - 0.5).abs() < 1e-12);
        assert!(aggregate(&results, Family::Flying).is_empty());
    }
}
