//! Evaluation rows (one per family, setup, seed and DAgger iteration) and their aggregation
//! over seeds: mean ± 95% confidence interval (Student's t).

use crate::data::dataset::Dataset;
use crate::error::Result;
use crate::experiment::config::ExperimentConfig;
use crate::model::policy::Policy;
use crate::model::PolicyNet;
use crate::rollout::simpool::{autonomy_pct, EpisodeOutcome};
use bridge::wire::Family;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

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
    /// The policy on held-out expert frames, open loop (none for the expert's own row).
    #[serde(default)]
    pub open_loop: Option<OpenLoop>,
}

/// How a policy acts on held-out frames that the expert drove, open loop: how far its action is
/// from the expert's on the center camera, and how its action changes when it is shown another
/// camera's image of the same moment instead: the correction it has learned for that
/// displacement, beside the one the simulator declares (what the all-cameras labels carry).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct OpenLoop {
    pub frames: usize,
    /// The dataset's cameras, in its order.
    pub cameras: Vec<String>,
    /// Root mean square of (policy − expert) on the center camera's frames, per action.
    pub center_rmse: Vec<f64>,
    /// Per camera, in the dataset's order: mean over frames of π(camera) − π(center), per action.
    pub response: Vec<Vec<f64>>,
    /// Per camera: the mean declared label correction, per action.
    pub declared: Vec<Vec<f64>>,
    /// For the setups that add rows for the other cameras: how the policy answers those rows of
    /// the same frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub side: Option<SideAnswer>,
}

/// How a policy's head answers the rows its setup adds for the other cameras (the maps'
/// predictions, or the real embeddings for `all-cameras`), made from held-out frames: did it
/// learn the declared correction on them (`predicted`), and how much of a real camera's shift
/// lies along the predicted one (`along`). A head answering its predicted rows with the declared
/// correction and the real cameras with much less has learned what it was taught on a shift
/// that the real one does not follow (the maps' direction or length), not too little.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SideAnswer {
    /// Per camera, in the dataset's order (zero for the center): mean over frames of
    /// π(predicted z_j) − π(z_c), per action.
    pub predicted: Vec<Vec<f64>>,
    /// Per camera: mean of π(z_c + P d) − π(z_c), with d = z_j − z_c the real shift and P the
    /// projection on the predicted shift's direction.
    pub along: Vec<Vec<f64>>,
    /// Per camera: mean of π(z_c + (I − P) d) − π(z_c), the answer to what of the real shift
    /// lies across the predicted one: where along is right and the real camera's answer is
    /// not, this is what takes it away. Empty in results written before it was measured.
    #[serde(default)]
    pub across: Vec<Vec<f64>>,
    /// For each of [`SideAnswer::PARTS`], per camera: mean of π(z_c + α (p_j − z_c)) − π(z_c),
    /// the answer to that part of the predicted shift. A head whose answer grows in proportion
    /// corrects a small displacement by a small amount; one that answers the whole shift and
    /// not its parts corrects only the displacement of the camera it was shown. Empty in
    /// results written before it was measured.
    #[serde(default)]
    pub part_predicted: Vec<Vec<Vec<f64>>>,
    /// The same on the real shift: mean of π(z_c + α (z_j − z_c)) − π(z_c).
    #[serde(default)]
    pub part_real: Vec<Vec<Vec<f64>>>,
}

impl SideAnswer {
    /// The parts of a shift at which `part_predicted` and `part_real` are measured.
    pub const PARTS: [f64; 2] = [0.25, 0.5];

    /// `z`: `[N, n_cams, D]`, the real embeddings of the frames; `side`: the setup's rows for
    /// every camera but `center`, in the dataset's order, `[N, D]` each.
    pub fn measure(head: &PolicyNet, z: &Tensor, side: &[Tensor], center: usize) -> SideAnswer {
        let dev = head.device();
        let n_cams = z.size()[1] as usize;
        let zc = z.select(1, center as i64).to_device(dev);
        let act = |x: &Tensor| tch::no_grad(|| head.forward(x));
        let at_center = act(&zc);
        let n_act = at_center.size()[1] as usize;
        let mean_change = |x: &Tensor| -> Vec<f64> {
            let d = (act(x) - &at_center).mean_dim(0i64, false, Kind::Double);
            (0..n_act).map(|k| d.double_value(&[k as i64])).collect()
        };
        let (mut predicted, mut along, mut across) = (
            vec![vec![0.0; n_act]; n_cams],
            vec![vec![0.0; n_act]; n_cams],
            vec![vec![0.0; n_act]; n_cams],
        );
        let mut part_predicted = vec![vec![vec![0.0; n_act]; n_cams]; Self::PARTS.len()];
        let mut part_real = part_predicted.clone();
        let others = (0..n_cams).filter(|&j| j != center);
        for (j, p) in others.zip(side) {
            let p = p.to_device(dev);
            let real = z.select(1, j as i64).to_device(dev) - &zc;
            let shift = &p - &zc;
            for (k, &a) in Self::PARTS.iter().enumerate() {
                part_predicted[k][j] = mean_change(&(&zc + &shift * a));
                part_real[k][j] = mean_change(&(&zc + &real * a));
            }
            let unit = &shift
                / shift
                    .norm_scalaropt_dim(2, [1i64].as_slice(), true)
                    .clamp_min(1e-12);
            let length = (&real * &unit).sum_dim_intlist([1i64].as_slice(), true, Kind::Float);
            let projected = length * unit;
            predicted[j] = mean_change(&p);
            along[j] = mean_change(&(&zc + &projected));
            across[j] = mean_change(&(&zc + &real - projected));
        }
        SideAnswer {
            predicted,
            along,
            across,
            part_predicted,
            part_real,
        }
    }
}

impl OpenLoop {
    /// Measures `policy` on every sample of `data` (the center camera is `center`).
    pub fn measure(policy: &Policy, data: &Dataset, center: usize) -> Result<OpenLoop> {
        let spec = data.spec();
        let (n_cams, n_act) = (spec.n_cams(), spec.n_actions as usize);
        let (w, h) = (spec.width as usize, spec.height as usize);
        let mut sq = vec![0.0f64; n_act];
        let mut response = vec![vec![0.0f64; n_act]; n_cams];
        let mut declared = vec![vec![0.0f64; n_act]; n_cams];
        let all: Vec<usize> = (0..data.len()).collect();
        for batch in all.chunks(256) {
            let act = |cam: usize| {
                let imgs: Vec<&[u8]> = batch.iter().map(|&i| data.image(i, cam)).collect();
                policy.act_resized(&imgs, w, h)
            };
            let at_center = act(center)?;
            for (&i, a) in batch.iter().zip(&at_center) {
                for (k, (p, e)) in a.iter().zip(data.action(i)).enumerate() {
                    sq[k] += f64::from(p - e).powi(2);
                }
            }
            for cam in (0..n_cams).filter(|&c| c != center) {
                for ((&i, a), c) in batch.iter().zip(act(cam)?).zip(&at_center) {
                    for k in 0..n_act {
                        response[cam][k] += f64::from(a[k] - c[k]);
                    }
                    for (k, d) in data
                        .label_correction(i, cam)?
                        .iter()
                        .enumerate()
                        .take(n_act)
                    {
                        declared[cam][k] += f64::from(*d);
                    }
                }
            }
        }
        let n = data.len().max(1) as f64;
        let mean = |v: Vec<Vec<f64>>| -> Vec<Vec<f64>> {
            v.into_iter()
                .map(|r| r.into_iter().map(|x| x / n).collect())
                .collect()
        };
        Ok(OpenLoop {
            frames: data.len(),
            cameras: spec.camera_names.clone(),
            center_rmse: sq.into_iter().map(|x| (x / n).sqrt()).collect(),
            response: mean(response),
            declared: mean(declared),
            side: None,
        })
    }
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
            open_loop: None,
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

/// How well maps fitted in the representation's theme predict the camera shifts of the
/// policy's theme, on the policy data's own embeddings (the out-of-distribution question: do
/// the maps carry over?).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MapTransfer {
    pub family: Family,
    /// Where the maps were fitted, and where they are measured.
    pub fitted_in: String,
    pub measured_in: String,
    /// `learned` or `translation`.
    pub map: String,
    pub camera: String,
    /// `‖M(Z_c) − Z_j‖² / ‖Z_c − Z_j‖²` (1: no better than predicting no change).
    pub ratio: f64,
    /// Mean cosine between the predicted and the real shift.
    pub cos: f64,
    /// Mean length of the predicted shift over that of the real one (0 in results written
    /// before it was measured).
    #[serde(default)]
    pub length: f64,
    /// Seed of the representation the maps belong to: one per policy seed without
    /// `share_representation` (`None` in results written before it was recorded, which kept
    /// the last representation's only).
    #[serde(default)]
    pub seed: Option<u64>,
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
    /// The out-of-distribution maps on the policy's theme (none when both themes are one).
    #[serde(default)]
    pub map_transfer: Vec<MapTransfer>,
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

    /// The open-loop figures are the policy's own actions on those frames: recomputed here
    /// sample by sample (and over more samples than one batch) they agree.
    #[test]
    fn open_loop_measures_the_policy_on_every_camera() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(3);
        let tmp = tempfile::tempdir().unwrap();
        let ds = crate::data::fixture::dataset(tmp.path(), 300, 9);
        let model = crate::data::fixture::test_model_cfg();
        let p = Policy::new(&model, 1, "center", tch::Device::Cpu).unwrap();
        let o = OpenLoop::measure(&p, &ds, 1).unwrap();
        assert_eq!(o.frames, 300);
        assert_eq!(o.cameras, ["left", "center", "right"]);
        let one = |i: usize, cam: usize| f64::from(p.act(&[ds.image(i, cam)]).unwrap()[0][0]);
        let n = ds.len() as f64;
        let rmse = ((0..ds.len())
            .map(|i| (one(i, 1) - f64::from(ds.action(i)[0])).powi(2))
            .sum::<f64>()
            / n)
            .sqrt();
        assert!((o.center_rmse[0] - rmse).abs() < 1e-4, "{o:?} vs {rmse}");
        for (cam, declared) in [(0, 0.05), (2, -0.05)] {
            let r = (0..ds.len()).map(|i| one(i, cam) - one(i, 1)).sum::<f64>() / n;
            assert!(
                (o.response[cam][0] - r).abs() < 1e-4,
                "{o:?}: camera {cam} {r}"
            );
            assert!((o.declared[cam][0] - declared).abs() < 1e-6, "{o:?}");
        }
        assert_eq!(o.response[1], [0.0]);
        assert_eq!(o.declared[1], [0.0]);
    }

    /// With a linear head the answers are its weights times the shifts: a predicted shift twice
    /// the real one's length is answered twice as much as the real shift along it, and a real
    /// shift perpendicular to the predicted one gets nothing along it and all of it across.
    #[test]
    fn side_answer_takes_the_real_shift_along_the_predicted_one() {
        let _g = crate::data::fixture::torch_lock();
        tch::manual_seed(5);
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let head = PolicyNet::new(&vs.root(), 4, &[], 1);
        let unit = |k: i64| {
            Tensor::eye(4, (Kind::Float, tch::Device::Cpu))
                .get(k)
                .unsqueeze(0)
        };
        let zc = Tensor::randn([50, 4], (Kind::Float, tch::Device::Cpu));
        // Real shifts: the left camera along e0, the right one along e1.
        let z = Tensor::stack(&[&zc + unit(0), zc.shallow_clone(), &zc + unit(1)], 1);
        let side = [&zc + unit(0) * 2.0, &zc + unit(2) * 0.5];
        let a = SideAnswer::measure(&head, &z, &side, 1);
        let w = |k: i64| {
            tch::no_grad(|| head.forward(&unit(k)) - head.forward(&unit(k).zeros_like()))
                .double_value(&[0, 0])
        };
        let close = |x: f64, y: f64| (x - y).abs() < 1e-5;
        assert!(close(a.predicted[0][0], 2.0 * w(0)), "{a:?}");
        assert!(close(a.along[0][0], w(0)), "{a:?}");
        assert!(close(a.predicted[2][0], 0.5 * w(2)), "{a:?}");
        assert!(close(a.along[2][0], 0.0), "{a:?}");
        assert!(close(a.across[0][0], 0.0), "{a:?}");
        assert!(close(a.across[2][0], w(1)), "{a:?}");
        assert_eq!(
            (
                a.predicted[1].clone(),
                a.along[1].clone(),
                a.across[1].clone()
            ),
            (vec![0.0], vec![0.0], vec![0.0])
        );
        // A linear head answers a part of a shift with that part of its answer.
        for (k, &part) in SideAnswer::PARTS.iter().enumerate() {
            assert!(close(a.part_predicted[k][0][0], part * 2.0 * w(0)), "{a:?}");
            assert!(close(a.part_real[k][0][0], part * w(0)), "{a:?}");
            assert!(close(a.part_real[k][2][0], part * w(1)), "{a:?}");
        }
    }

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
            map_transfer: Vec::new(),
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
