//! Render throughput of the built-in simulators: camera frames per second at the default rig,
//! on one thread and on every thread of the global rayon pool.

use crate::rig::default_rig;
use bridge::wire::Family;
use sim::{EpisodeConfig, Simulator};
use std::time::{Duration, Instant};

/// CPU time of the calling thread, nanoseconds, where Linux exposes it: lets single-thread
/// figures be measured per CPU-second on a machine that is busy with other work.
#[cfg(test)]
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// One family and theme.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchRow {
    pub family: Family,
    pub theme: String,
    pub width: u32,
    pub height: u32,
    pub cameras: usize,
    /// Camera images per second on a single-thread pool.
    pub fps_one_thread: f64,
    /// Camera images per second on the global pool.
    pub fps_all_threads: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct BenchReport {
    /// Threads of the global pool.
    pub threads: usize,
    pub rows: Vec<BenchRow>,
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "render benchmark (camera frames/s; {} threads in the pool)",
            self.threads
        )?;
        writeln!(
            f,
            "| family | theme | size | cameras | 1 thread | {} threads |",
            self.threads
        )?;
        writeln!(f, "|---|---|---|---|---:|---:|")?;
        for r in &self.rows {
            writeln!(
                f,
                "| {} | {} | {}×{} | {} | {:.0} | {:.0} |",
                r.family,
                r.theme,
                r.height,
                r.width,
                r.cameras,
                r.fps_one_thread,
                r.fps_all_threads
            )?;
        }
        Ok(())
    }
}

/// Drive the expert (it keeps lapping after the route is done) and render every step until
/// `budget` has been spent rendering; returns camera frames per second.
fn measure(sim: &mut dyn Simulator, budget: Duration) -> f64 {
    let n = sim.cameras().len();
    let mut out = vec![Vec::new(); n];
    sim.render(&mut out); // warm-up: sizes the buffers
    let mut spent = Duration::ZERO;
    let mut frames = 0usize;
    while spent < budget {
        let a = sim.expert_action();
        if sim.step(&a).is_err() {
            break;
        }
        let t = Instant::now();
        sim.render(&mut out);
        spent += t.elapsed();
        frames += n;
    }
    frames as f64 / spent.as_secs_f64()
}

/// Measure every built-in family and theme at its default rig (66×200), spending about
/// `seconds_per_case` rendering per case and thread setting.
pub fn bench_render(seconds_per_case: f32) -> BenchReport {
    let budget = Duration::from_secs_f32(seconds_per_case.max(0.05));
    let cases = [
        (Family::Ground, "rural"),
        (Family::Ground, "urban"),
        (Family::Flying, "park"),
        (Family::Flying, "city"),
    ];
    let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().ok();
    let rows = cases
        .iter()
        .map(|&(family, theme)| {
            let rig = default_rig(family);
            let make = || -> Box<dyn Simulator> {
                let speed = crate::rig::default_speed(family);
                let mut sim = crate::rig::builtin(family, rig.clone());
                let cfg = EpisodeConfig {
                    seed: 1,
                    theme: theme.into(),
                    speed,
                    noise_seed: 1,
                };
                // The theme comes from the simulator's own list, so reset cannot refuse it.
                let _ = sim.reset(&cfg);
                sim
            };
            let mut sim = make();
            let fps_one_thread = match &single {
                Some(pool) => pool.install(|| measure(sim.as_mut(), budget)),
                None => measure(sim.as_mut(), budget),
            };
            let mut sim = make();
            let fps_all_threads = measure(sim.as_mut(), budget);
            BenchRow {
                family,
                theme: theme.to_string(),
                width: rig.width,
                height: rig.height,
                cameras: sim.cameras().len(),
                fps_one_thread,
                fps_all_threads,
            }
        })
        .collect();
    BenchReport {
        threads: rayon::current_num_threads(),
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_reports_every_case() {
        let r = bench_render(0.05);
        assert_eq!(r.rows.len(), 4);
        assert!(r
            .rows
            .iter()
            .all(|row| row.fps_one_thread > 0.0 && row.fps_all_threads > 0.0));
        assert!(r.to_string().contains("| flying | city |"));
    }

    /// Prints the figures: `cargo test --release -p equibridge-worlds bench_print -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn bench_print() {
        println!("{}", bench_render(2.0));
    }
}

#[cfg(test)]
mod workload {
    use super::*;

    /// A fixed workload for instruction counting (`perf stat`), immune to a busy machine:
    /// `EQB_CASE=flying-city cargo test --release -p equibridge-worlds workload -- --ignored`.
    #[test]
    #[ignore]
    fn fixed_render_workload() {
        let case = std::env::var("EQB_CASE").unwrap_or_else(|_| "ground-rural".into());
        let (family, theme) = case.split_once('-').expect("family-theme");
        let family: Family = family.parse().expect("family");
        let mut sim = crate::builtin(family, default_rig(family));
        let speed = crate::rig::default_speed(family);
        sim.reset(&EpisodeConfig {
            seed: 1,
            theme: theme.into(),
            speed,
            noise_seed: 1,
        })
        .expect("theme");
        let mut out = vec![Vec::new(); sim.cameras().len()];
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("pool");
        let frames = 300;
        let cpu = pool.install(|| {
            let c0 = thread_cpu_ns().unwrap_or(0);
            for _ in 0..frames {
                let a = sim.expert_action();
                sim.step(&a).unwrap();
                sim.render(&mut out);
            }
            thread_cpu_ns().unwrap_or(0) - c0
        });
        let fps = (frames * out.len()) as f64 / (cpu as f64 * 1e-9);
        println!("{case}: {fps:.0} camera frames per CPU-second");
        if family == Family::Ground {
            let g = crate::GroundSim::new(default_rig(family));
            let sc = g.scene();
            let empty = crate::render::Scene::new(
                sc.style,
                sc.raster.clone(),
                vec![],
                vec![],
                sc.atmosphere.clone(),
            );
            let cpu = pool.install(|| {
                let c0 = thread_cpu_ns().unwrap_or(0);
                for _ in 0..frames {
                    crate::render::render_rig(
                        &empty,
                        g.render_cameras(),
                        &g.vehicle_pose(),
                        &mut out,
                    );
                }
                thread_cpu_ns().unwrap_or(0) - c0
            });
            println!(
                "no prims: {:.0}",
                (frames * out.len()) as f64 / (cpu as f64 * 1e-9)
            );
        }
    }
}
