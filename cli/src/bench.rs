//! The learner's benchmarks: `bench train` (training and inference throughput against the
//! FLOPs counted) and `bench loop`, the closed loop at full speed. N built-in simulators serve as tasks
//! on one Zenoh session, in lockstep; one learner (a `SimPool` with an untrained policy of the
//! chosen size, as in an evaluation) answers every step with batched inference on the center
//! camera. Prints aggregate steps/s and each simulator's frame → action latency (from handing a
//! frame to Zenoh to receiving the action for that step, inference included).

use crate::serve::{self, SimTasks};
use anyhow::{Context, Result};
use bridge::latency::LatencyHistogram;
use bridge::wire::{DriverMode, Family};
use bridge::{NodeId, ZenohArgs};
use learner::rollout::simpool::{EpisodeJob, PoolConfig, SimPool, POLICY_CAMERA};
use learner::{ModelConfig, Policy, Variant};
use sim::AdapterConfig;
use std::time::{Duration, Instant};

/// Benchmarks: print figures, assert nothing.
#[derive(clap::Subcommand)]
pub enum BenchCommand {
    #[command(flatten)]
    Host(crate::host::HostBench),
    /// Representation and policy learning throughput, inference latency.
    Train {
        /// cpu, cuda or auto.
        #[arg(long, default_value = "auto")]
        device: String,
        /// Cameras per sample (3 ground, 5 flying).
        #[arg(long, default_value_t = 3)]
        cameras: usize,
        #[arg(long, default_value_t = 5)]
        repr_steps: usize,
        /// Training batch (the paper's 64).
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// torch intra-op threads (default: libtorch's choice, one per core).
        #[arg(long)]
        threads: Option<i32>,
        /// Models to measure: pilotnet, quick (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "pilotnet,quick")]
        variants: Vec<learner::Variant>,
        /// Also time every layer alone (forward + backward) against its counted FLOPs.
        #[arg(long)]
        layers: bool,
        /// Lay the per-layer timings' activations and weights out in NHWC.
        #[arg(long)]
        channels_last: bool,
        /// L_eq-rc on this many ordered camera pairs drawn per batch (`representation.loss.eq_rc_pairs`; default: all).
        #[arg(long)]
        eq_rc_pairs: Option<usize>,
        /// Side of the square fp32 matrix product timed after every representation step, for
        /// training's share of the machine's rate (0: none; scripts/bench-pytorch passes 0 so
        /// that tch and PyTorch do the same work between their steps).
        #[arg(long, default_value_t = 1536)]
        matmul_n: i64,
        /// Print the figures as JSON (for scripts/bench-pytorch).
        #[arg(long)]
        json: bool,
    },
    /// The closed loop: N built-in simulators in lockstep, one learner answering every step
    /// with batched policy inference; steps/s and frame → action latency.
    Loop(LoopArgs),
}

impl BenchCommand {
    pub async fn run(self) -> Result<()> {
        match self {
            BenchCommand::Host(h) => h.run().await?,
            BenchCommand::Loop(args) => {
                println!("{}", crate::machine::describe());
                run(args).await?;
            }
            BenchCommand::Train {
                device,
                cameras,
                repr_steps,
                batch,
                threads,
                variants,
                layers,
                channels_last,
                eq_rc_pairs,
                matmul_n,
                json,
            } => {
                let device = learner::parse_device(&device)?;
                let opts = learner::bench::BenchOptions {
                    device,
                    n_cams: cameras,
                    n_actions: if cameras == 5 { 2 } else { 1 },
                    repr_steps,
                    batch,
                    threads,
                    variants,
                    layers,
                    channels_last,
                    eq_rc_pairs,
                    matmul_n,
                    ..Default::default()
                };
                let report =
                    tokio::task::spawn_blocking(move || learner::bench::run_benchmarks(&opts))
                        .await??;
                if json {
                    println!("{}", serde_json::to_string_pretty(&report)?);
                } else {
                    println!("{}\n{report}", crate::machine::describe());
                    if let Some((faults, sys)) = learner::alloc::process_faults() {
                        let kept = learner::alloc::keeps_freed_memory();
                        println!(
                        "process: {faults} minor page faults, {sys:.1} s system time; allocator: {}; GOMP_SPINCOUNT {}",
                        if kept {
                            "freed memory kept (learner::alloc)"
                        } else {
                            "glibc defaults"
                        },
                        learner::omp::spincount()
                    );
                    }
                }
            }
        }
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct LoopArgs {
    /// Simulator counts to measure, one run each.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    pub sims: Vec<usize>,
    #[arg(long, default_value = "ground")]
    pub family: Family,
    /// Policy network (its input size is the rig's image size).
    #[arg(long, default_value = "pilotnet")]
    pub variant: Variant,
    /// Episodes per simulator.
    #[arg(long, default_value_t = 2)]
    pub episodes: usize,
    /// Steps per episode.
    #[arg(long, default_value_t = 300)]
    pub steps: u32,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// torch intra-op threads (default: libtorch's choice).
    #[arg(long)]
    pub threads: Option<i32>,
    /// How long the learner waits for more simulators' frames before running inference on
    /// the batch it has (the run's `PoolConfig::batch_window`).
    #[arg(long, default_value_t = 3.0)]
    pub batch_window_ms: f64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Figures of one simulator count.
struct LoopRow {
    sims: usize,
    steps: u64,
    wall_s: f64,
    p50_ms: Option<f64>,
    p99_ms: Option<f64>,
    late: u64,
}

pub async fn run(args: LoopArgs) -> Result<()> {
    if let Some(t) = args.threads {
        tch::set_num_threads(t);
    }
    let device = learner::parse_device(&args.device)?;
    let model = ModelConfig {
        variant: args.variant,
        ..ModelConfig::default()
    };
    let ks = args.zenoh.key_space()?;
    let session = args.zenoh.open().await?;
    let mut rows = Vec::new();
    for (round, &n) in args.sims.iter().enumerate() {
        rows.push(
            one_round(&args, &session, &ks, &model, device, round, n)
                .await
                .with_context(|| format!("{n} simulators"))?,
        );
    }
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing session: {e}"))?;
    println!(
        "closed loop: {} simulators in lockstep, {} at {}×{} on {device:?} ({} torch threads, GOMP_SPINCOUNT {}), {} episodes × {} steps per simulator, batch window {} ms",
        args.family,
        args.variant,
        model.height(),
        model.width(),
        tch::get_num_threads(),
        learner::omp::spincount(),
        args.episodes,
        args.steps,
        args.batch_window_ms
    );
    println!(
        "| simulators | steps | wall s | steps/s | frame → action p50 ms | p99 ms | late actions |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|");
    let ms = |v: Option<f64>| v.map_or_else(|| "-".into(), |x| format!("{x:.2}"));
    for r in rows {
        println!(
            "| {} | {} | {:.2} | {:.0} | {} | {} | {} |",
            r.sims,
            r.steps,
            r.wall_s,
            r.steps as f64 / r.wall_s,
            ms(r.p50_ms),
            ms(r.p99_ms),
            r.late
        );
    }
    Ok(())
}

async fn one_round(
    args: &LoopArgs,
    session: &zenoh::Session,
    ks: &bridge::KeySpace,
    model: &ModelConfig,
    device: tch::Device,
    round: usize,
    n: usize,
) -> Result<LoopRow> {
    let family = args.family;
    let mut tasks = SimTasks::default();
    let mut stats = Vec::new();
    for i in 0..n {
        let id = NodeId::new(format!("bench-loop-{}-{round}-{i}", std::process::id()))?;
        let rig = serve::rig(
            family,
            None,
            Some(model.width() as u32),
            Some(model.height() as u32),
            sim::LabelSource::Expert,
        );
        let mut ac = AdapterConfig::new(id, worlds::default_speed(family), rig);
        ac.max_steps = args.steps.max(1);
        stats.push(tasks.spawn(session, ks, family, ac)?);
    }
    let pool_cfg = PoolConfig {
        batch_window: Duration::from_secs_f64(args.batch_window_ms.max(0.0) * 1e-3),
        ..PoolConfig::default()
    };
    let mut pool = SimPool::new(session, ks, family, pool_cfg).await?;
    pool.wait_for(n, Duration::from_secs(30)).await?;
    // What the simulators declared: the pool fetched every SimInfo when they joined.
    let info = pool
        .sim_infos()
        .into_iter()
        .next()
        .context("no simulator joined")?;
    let n_actions = info.actions.len() as i64;
    let theme = info
        .episode
        .themes
        .first()
        .cloned()
        .context("the simulator lists no theme")?;
    let mut policy = Policy::new(model, n_actions, "bench", device)?;
    let jobs: Vec<EpisodeJob> = (0..n * args.episodes)
        .map(|k| EpisodeJob {
            key: format!("bench-{k}"),
            seed: 1000 + k as u64,
            theme: theme.clone(),
            driver: DriverMode::Policy,
            max_steps: args.steps,
            cameras: Some(vec![POLICY_CAMERA.to_string()]),
            disturbance: None,
        })
        .collect();
    let t = Instant::now();
    let outcomes = pool
        .run_jobs(jobs, Some(&mut policy), &mut |_, _, _| Ok(()))
        .await?;
    let wall_s = t.elapsed().as_secs_f64();
    tasks.stop().await?;
    let latency = LatencyHistogram::default();
    let mut late = 0;
    for s in &stats {
        latency.merge(&s.action_latency);
        late += s.late_actions.load(std::sync::atomic::Ordering::Relaxed);
    }
    Ok(LoopRow {
        sims: n,
        steps: outcomes.iter().map(|o| o.steps).sum(),
        wall_s,
        p50_ms: latency.quantile_ms(0.5),
        p99_ms: latency.quantile_ms(0.99),
        late,
    })
}
