//! A learner with two healthy simulators and a crowd of bad ones: rogues that break one rule
//! each (garbage PNG, extreme or wrong-length expert actions, a forged `done`, tiny images,
//! another rig sorting first, a reset never answered, themes the run does not use), liveliness
//! tokens with nobody behind
//! them, and a forged far-ahead step on a healthy simulator's own key. The run must complete
//! with exactly the healthy simulators' episodes stored, every dataset verifying clean, and
//! every rogue quarantined and named in the report.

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

const ROGUES: [(&str, Fault, &str); 8] = [
    ("a-rig", Fault::WrongRig, "rig-mismatch"),
    ("b-png", Fault::PngGarbage, "invalid"),
    ("c-extreme", Fault::ExtremeExpert, "invalid"),
    ("d-length", Fault::ExpertLength, "invalid"),
    ("e-done", Fault::ForgedDone, "invalid"),
    ("f-tiny", Fault::TinyImage, "invalid"),
    ("g-silent", Fault::SilentControl, "unresponsive"),
    ("i-day", Fault::OtherThemes, "incapable"),
];

#[test]
fn bad_simulators_are_quarantined_and_the_run_completes_with_clean_data() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = prefix("faults");
    let port = free_port();
    let config = config(tmp.path());
    let run_dir = tmp.path().join("run");
    let log = tmp.path().join("learner.log");
    let mut learner = Proc::start(
        "learner",
        &[
            "learn".to_string(),
            "--config".into(),
            config.display().to_string(),
            "--run-dir".into(),
            run_dir.display().to_string(),
        ]
        .into_iter()
        .chain(router_flags(&prefix, port))
        .collect::<Vec<_>>(),
        Some(&log),
    );
    wait_port(port, Duration::from_secs(30));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let ks = KeySpace::new(&prefix).unwrap();
    let session = rt.block_on(client_args(&prefix, port).open()).unwrap();
    // The rogues and the bogus tokens come first, so they are there when collection starts.
    let _rogues: Vec<rogue::Rogue> = rt.block_on(async {
        let mut v = Vec::new();
        for (id, fault, _) in ROGUES {
            v.push(rogue::start(&session, &ks, id, fault).await);
        }
        v
    });
    let _tokens = rt.block_on(rogue::bogus_tokens(&session, &ks, 20));
    let _healthy = start_sims("ground", "h", 2, &client_flags(&prefix, port), None);
    rt.block_on(async {
        tokio::time::timeout(
            Duration::from_secs(120),
            rogue::forge_far_step(&session, &ks, "h-0"),
        )
        .await
        .expect("a frame of h-0 to forge from");
    });

    let ok = learner.wait(Duration::from_secs(500));
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert_eq!(ok, Some(true), "learner failed:\n{text}");

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("results.json")).unwrap())
            .unwrap();
    let q = r["quarantined"].as_array().unwrap();
    let day = q.iter().find(|x| x["sim_id"] == "i-day");
    assert!(
        day.is_some_and(|x| x["reason"].as_str().unwrap().contains("no theme")),
        "{q:?}"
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
    // The forged step was rejected, not taken as h-0's position in its episode.
    assert!(text.contains("beyond the episode's"), "{text}");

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
