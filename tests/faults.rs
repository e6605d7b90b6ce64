//! A learner with two healthy simulators and a crowd of bad ones: rogues that break one rule
//! each (garbage PNG, extreme or wrong-length expert actions, a forged `done`, tiny images,
//! another rig sorting first, a reset never answered, themes the run does not use, bundles
//! mutated by the fuzzer, 48 MiB bundles), liveliness tokens with nobody behind them, a
//! forged far-ahead step on one healthy simulator's own key and 20,000 on the other's. The run
//! must complete with exactly the healthy simulators' episodes stored, every dataset verifying
//! clean, every rogue quarantined and named in the report, and the learner's peak memory
//! within the frame queue's byte bound of the same run without the rogues.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use bridge::KeySpace;
use equibridge_e2e::rogue::{self, Fault};
use equibridge_e2e::*;
use std::path::Path;
use std::time::Duration;

fn config(dir: &Path) -> std::path::PathBuf {
    let cfg = r#"
name = "faults"
families = ["ground"]
seeds = [0]
share_representation = true
setups = ["center", "equivariant"]
device = "cpu"
threads = 1
[model]
variant = "quick"
[representation.train]
epochs = 1
quiet = true
[representation.map_fit]
epochs = 0
[policy]
epochs = 2
quiet = true
[collect]
routes = [1, 2, 3]
steps = 40
[dagger]
iterations = 1
routes = [4]
steps = 30
[eval]
routes = [101]
steps = 30
[sims]
per_family = 2
discovery_timeout_s = 20.0
stall_timeout_s = 10.0
"#;
    let p = dir.join("faults.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

const ROGUES: [(&str, Fault, &str); 10] = [
    ("a-rig", Fault::WrongRig, "rig-mismatch"),
    ("b-png", Fault::PngGarbage, "invalid"),
    ("c-extreme", Fault::ExtremeExpert, "invalid"),
    ("d-length", Fault::ExpertLength, "invalid"),
    ("e-done", Fault::ForgedDone, "invalid"),
    ("f-tiny", Fault::TinyImage, "invalid"),
    ("g-silent", Fault::SilentControl, "unresponsive"),
    ("i-day", Fault::OtherThemes, "incapable"),
    ("j-mutant", Fault::Mutant, "invalid"),
    ("k-oversized", Fault::Oversized, "unresponsive"),
];

/// A learner process on its own router port, logging to `log`.
fn learner(prefix: &str, port: u16, config: &Path, run_dir: &Path, log: &Path) -> Proc {
    let p = Proc::start(
        "learner",
        &[
            "learn".to_string(),
            "--config".into(),
            config.display().to_string(),
            "--run-dir".into(),
            run_dir.display().to_string(),
        ]
        .into_iter()
        .chain(router_flags(prefix, port))
        .collect::<Vec<_>>(),
        Some(log),
    );
    wait_port(port, Duration::from_secs(30));
    p
}

#[test]
fn bad_simulators_are_quarantined_and_the_run_completes_with_clean_data() {
    let tmp = tempfile::tempdir().unwrap();
    let config = config(tmp.path());

    // The same run with the two healthy simulators alone: its peak memory is the baseline.
    let base_mb = {
        let prefix = prefix("faults-base");
        let port = free_port();
        let log = tmp.path().join("base.log");
        let mut l = learner(&prefix, port, &config, &tmp.path().join("base"), &log);
        let _sims = start_sims("ground", "h", 2, &client_flags(&prefix, port), None);
        let ok = l.wait(Duration::from_secs(300));
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        assert_eq!(ok, Some(true), "baseline learner failed:\n{text}");
        l.peak_mb
    };

    let prefix = prefix("faults");
    let port = free_port();
    let run_dir = tmp.path().join("run");
    let log = tmp.path().join("learner.log");
    let mut learner = learner(&prefix, port, &config, &run_dir, &log);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let ks = KeySpace::new(&prefix).unwrap();
    let session = rt.block_on(client_args(&prefix, port).open()).unwrap();
    // The rogues and the bogus tokens come first, so they are there when collection starts.
    // Each on a session of its own (`rogue::Rogue`).
    let _rogues: Vec<rogue::Rogue> = rt.block_on(async {
        let mut v = Vec::new();
        for (id, fault, _) in ROGUES {
            v.push(rogue::start(&client_args(&prefix, port), &ks, id, fault).await);
        }
        v
    });
    let _tokens = rt.block_on(rogue::bogus_tokens(&session, &ks, 20));
    let (far, flood) = rt.block_on(async {
        (
            rogue::Forger::new(&session, &ks, "h-0").await,
            rogue::Forger::new(&session, &ks, "h-1").await,
        )
    });
    let far = rt.spawn(far.far_step());
    let flood = rt.spawn(flood.flood(20_000));
    let _healthy = start_sims("ground", "h", 2, &client_flags(&prefix, port), None);
    rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(120), async {
            far.await.unwrap();
            flood.await.unwrap();
        })
        .await
        .expect("frames of h-0 and h-1 to forge from");
    });

    let ok = learner.wait(Duration::from_secs(500));
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert_eq!(ok, Some(true), "learner failed:\n{text}");
    // Bounded memory: 20,000 forged frames and 48 MiB bundles may cost at most what the frame
    // queue is allowed to hold (pubsub::QUEUE_BYTES); before the bounds they cost 0.6–1.2 GB.
    let queue_mb = bridge::pubsub::QUEUE_BYTES as f64 / (1 << 20) as f64;
    eprintln!(
        "learner peak RSS: {:.0} MB with the rogues, {base_mb:.0} MB without",
        learner.peak_mb
    );
    assert!(
        learner.peak_mb < base_mb + queue_mb,
        "peak RSS {:.0} MB against {base_mb:.0} MB without the rogues",
        learner.peak_mb
    );

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("results.json")).unwrap())
            .unwrap();
    let q = r["quarantined"].as_array().unwrap();
    let day = q.iter().find(|x| x["sim_id"] == "i-day");
    assert!(
        day.is_some_and(|x| x["reason"].as_str().unwrap().contains("no theme")),
        "{q:?}\n{text}"
    );
    for (id, _, kind) in ROGUES {
        assert!(
            q.iter().any(|x| x["sim_id"] == id && x["kind"] == kind),
            "{id} not quarantined as {kind}: {q:?}\n{text}"
        );
    }
    assert!(
        !q.iter()
            .any(|x| x["sim_id"].as_str().unwrap().starts_with("h-")),
        "a healthy simulator was quarantined: {q:?}"
    );
    let report = std::fs::read_to_string(run_dir.join("report.md")).unwrap();
    assert!(report.contains("## Simulators not used"), "{report}");
    for (id, _, _) in ROGUES {
        assert!(
            report.contains(&format!("`{id}`")),
            "{id} not in the report"
        );
    }
    // The forged steps reached the learner and were rejected, not taken as h-0's or h-1's
    // position in their episodes (the datasets below are exact).
    assert!(
        text.contains("with a step beyond their episode's end rejected"),
        "{text}"
    );

    // Every dataset verifies clean and holds whole episodes of the healthy simulators only.
    for entry in std::fs::read_dir(run_dir.join("data")).unwrap() {
        let dir = entry.unwrap().path();
        let (ok, stdout) = dataset_cmd("verify", &dir);
        assert!(
            ok && stdout.contains("clean"),
            "{}: {stdout}",
            dir.display()
        );
        let sims = std::fs::read_to_string(dir.join("sims.json")).unwrap();
        for (id, _, _) in ROGUES {
            assert!(
                !sims.contains(&format!("\"{id}\"")),
                "{id} in {}",
                dir.display()
            );
        }
    }
    for theme in ["urban", "rural"] {
        let dir = run_dir.join("data").join(format!("ground-{theme}"));
        // 3 routes × 41 bundles (steps 0..=40).
        assert_eq!(count_samples(&dir), 123, "{theme}");
    }
}
