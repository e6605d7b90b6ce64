//! `equibridge compare`: two runs of one draw (the same seeds, routes and pushes), setup by
//! setup, paired per episode, so that a config change is judged by what it moved and by how
//! much, with the same hierarchical bootstrap as a report's own comparisons.

use anyhow::{bail, Context, Result};
use bridge::wire::Family;
use clap::Args;
use learner::experiment::evaluation::Results;
use learner::report::statistics::{self, AcrossRuns, GapClosed, Metric};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// The baseline: a run directory (its `results.json`) or a results file.
    pub baseline: PathBuf,
    /// The runs compared with it, each the same way.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Only these setups (repeatable; default: every setup both runs have).
    #[arg(long = "setup", value_name = "NAME")]
    pub setups: Vec<String>,
    /// Only this family (ground or flying).
    #[arg(long)]
    pub family: Option<Family>,
    /// What is compared per episode: cte (mean cross-track error, m), interventions (per
    /// episode) or lateral (mean horizontal distance to the path, m, from the trajectories:
    /// flight's cross-track error less its vertical part).
    #[arg(long, default_value = "cte")]
    pub metric: Metric,
    /// Bootstrap resamples.
    #[arg(long, default_value_t = 2000)]
    pub resamples: usize,
    /// Print JSON instead of markdown tables.
    #[arg(long)]
    pub json: bool,
}

/// Reads `path/results.json`, or `path` itself when it is a file.
pub fn load_results(path: &Path) -> Result<Results> {
    let file = if path.is_dir() {
        path.join("results.json")
    } else {
        path.to_path_buf()
    };
    let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", file.display()))
}

/// One run against the baseline, filtered as `args` asks.
struct Compared {
    name: String,
    rows: Vec<AcrossRuns>,
    gaps: Vec<GapClosed>,
}

pub fn run(args: CompareArgs) -> Result<()> {
    let metric = args.metric;
    let base = load_results(&args.baseline)?;
    let keep_family = |f: Family| args.family.is_none_or(|want| want == f);
    let keep_setup = |s: &str| args.setups.is_empty() || args.setups.iter().any(|w| w == s);
    let gaps_of = |r: &Results| -> Vec<GapClosed> {
        statistics::compute(r, args.resamples, 0)
            .gap_closed
            .into_iter()
            .filter(|g| g.upper == statistics::UPPER && keep_family(g.family))
            .collect()
    };
    let mut compared = Vec::new();
    for path in &args.runs {
        let run = load_results(path)?;
        let rows: Vec<AcrossRuns> = statistics::across_runs(&base, &run, metric, args.resamples, 0)
            .into_iter()
            .filter(|a| keep_family(a.difference.family) && keep_setup(&a.difference.subject))
            .collect();
        if rows.is_empty() {
            bail!(
                "{} and {} share no evaluated episode of the setups and family asked for",
                args.baseline.display(),
                path.display()
            );
        }
        compared.push(Compared {
            name: path.display().to_string(),
            gaps: gaps_of(&run),
            rows,
        });
    }
    if args.json {
        let v: Vec<serde_json::Value> = compared
            .iter()
            .map(|c| serde_json::json!({ "run": c.name, "paired": c.rows, "gap_closed": c.gaps }))
            .collect();
        let out = serde_json::json!({
            "baseline": args.baseline.display().to_string(),
            "baseline_gap_closed": gaps_of(&base),
            "runs": v,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    print!(
        "{}",
        markdown(
            &args.baseline.display().to_string(),
            &gaps_of(&base),
            &compared,
            metric
        )
    );
    Ok(())
}

fn markdown(
    baseline: &str,
    base_gaps: &[GapClosed],
    compared: &[Compared],
    metric: Metric,
) -> String {
    let unit = metric.label();
    let mut md = String::new();
    let _ = writeln!(md, "Baseline: {baseline}. Paired per (seed, route) episode, run − baseline, {unit}, 95 % hierarchical bootstrap (bold: the interval excludes zero).\n");
    let gap_line = |md: &mut String, name: &str, gaps: &[GapClosed]| {
        for g in gaps {
            let _ = writeln!(
                md,
                "- {name}: {} it {}: equivariant closes {:.0} % [{:.0}, {:.0}] of the center → all-cameras gap",
                g.family,
                g.iteration,
                100.0 * g.share,
                100.0 * g.lo,
                100.0 * g.hi
            );
        }
    };
    if metric == Metric::Cte {
        gap_line(&mut md, "baseline", base_gaps);
        let _ = writeln!(md);
    }
    for c in compared {
        let _ = writeln!(md, "### {}\n", c.name);
        let _ = writeln!(
            md,
            "| family | iteration | setup | episodes | baseline | run | run − baseline |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|");
        for a in &c.rows {
            let d = &a.difference;
            let cell = format!("{:+.3} [{:+.3}, {:+.3}]", d.mean, d.lo, d.hi);
            let cell = if d.separated() {
                format!("**{cell}**")
            } else {
                cell
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {:.3} | {:.3} | {cell} |",
                d.family, d.iteration, d.subject, d.episodes, a.baseline_mean, a.run_mean
            );
        }
        let _ = writeln!(md);
        if metric == Metric::Cte {
            gap_line(&mut md, "this run", &c.gaps);
            let _ = writeln!(md);
        }
    }
    md
}
