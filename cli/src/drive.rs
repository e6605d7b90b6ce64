//! `equibridge drive`: a trained policy drives the simulators on the bridge (or is exported as
//! one safetensors file), reporting what the evaluation reports.

use anyhow::{bail, Context, Result};
use bridge::wire::{DriverMode, Family};
use bridge::ZenohArgs;
use clap::Args;
use learner::experiment::evaluation::EvalRow;
use learner::rollout::disturbance::Disturbance;
use learner::rollout::simpool::{EpisodeJob, PoolConfig, SimPool, POLICY_CAMERA};
use learner::Policy;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Args)]
pub struct DriveArgs {
    /// The policy: a directory a run saved (`runs/<name>/models/policy-<family>-<setup>-s<seed>`)
    /// or a file `--export` wrote (`.safetensors`).
    pub policy: PathBuf,
    /// Write the policy as one safetensors file (weights, and its spec in the header) and exit.
    #[arg(long, value_name = "FILE")]
    pub export: Option<PathBuf>,
    /// The family of simulators to drive.
    #[arg(long, default_value = "ground")]
    pub family: Family,
    /// Route seeds, one episode each.
    #[arg(long, value_delimiter = ',', default_value = "101")]
    pub routes: Vec<u64>,
    #[arg(long, default_value_t = 200)]
    pub steps: u32,
    /// Theme (default: the first the simulators list).
    #[arg(long)]
    pub theme: Option<String>,
    /// Simulators to wait for before starting.
    #[arg(long, default_value_t = 1)]
    pub simulators: usize,
    /// Pushes on the actions, as `eval.disturbance` (every this many s; 0 = none).
    #[arg(long, default_value_t = 0.0)]
    pub push_every_s: f32,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub async fn run(args: DriveArgs) -> Result<()> {
    let device = learner::model::device::resolve(learner::DeviceChoice::Auto)?;
    let mut policy = Policy::load_any(&args.policy, device)
        .with_context(|| format!("loading the policy {}", args.policy.display()))?;
    if let Some(out) = &args.export {
        policy.export(out)?;
        println!(
            "{}: {} policy ({} at {}×{}, {} actions)",
            out.display(),
            policy.meta.setup,
            policy.meta.model.variant,
            policy.meta.model.height(),
            policy.meta.model.width(),
            policy.meta.n_actions
        );
        return Ok(());
    }
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let mut pool = SimPool::new(&session, &ks, args.family, PoolConfig::default()).await?;
    pool.wait_for(args.simulators.max(1), Duration::from_secs(30))
        .await?;
    let info = pool
        .sim_infos()
        .into_iter()
        .next()
        .context("no simulator joined")?;
    if info.actions.len() as i64 != policy.meta.n_actions {
        bail!(
            "{} declares {} actions, the policy outputs {}",
            info.sim_id,
            info.actions.len(),
            policy.meta.n_actions
        );
    }
    let theme = match &args.theme {
        Some(t) => t.clone(),
        None => info
            .episode
            .themes
            .first()
            .cloned()
            .context("the simulator lists no theme")?,
    };
    let pushes = Disturbance {
        interval_s: args.push_every_s,
        ..Disturbance::default()
    };
    pushes
        .validate("--push-every-s")
        .map_err(anyhow::Error::msg)?;
    let jobs: Vec<EpisodeJob> = args
        .routes
        .iter()
        .map(|&r| EpisodeJob {
            key: format!("drive/route-{r}"),
            seed: r,
            theme: theme.clone(),
            driver: DriverMode::Policy,
            max_steps: args.steps,
            cameras: Some(vec![POLICY_CAMERA.to_string()]),
            disturbance: pushes.enabled().then_some(pushes),
        })
        .collect();
    let mut outcomes = pool
        .run_jobs(jobs, Some(&mut policy), &mut |_, _, _| Ok(()))
        .await?;
    outcomes.sort_by_key(|o| o.seed);
    println!("| route | simulator | steps | CTE m | interventions | autonomy % |");
    println!("|---|---|---|---|---|---|");
    for o in &outcomes {
        println!(
            "| {} | {} | {} | {:.3} | {} | {:.1} |",
            o.seed, o.sim_id, o.steps, o.mean_cte_m, o.interventions, o.autonomy_pct
        );
    }
    let row = EvalRow::from_outcomes(args.family, &policy.meta.setup, 0, 0, &outcomes, 0.0);
    println!(
        "| all | | {} | {:.3} | {} ({:.2}/min) | {:.1} |",
        outcomes.iter().map(|o| o.steps).sum::<u64>(),
        row.mean_cte_m,
        row.interventions,
        row.interventions_per_min(),
        row.autonomy_pct
    );
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing session: {e}"))?;
    Ok(())
}
