//! The examples' custom simulators — `examples/rust-sim` (on the SDK alone) and
//! `examples/python-sim` — each a real process, serve a real learner run over Zenoh: it
//! collects from both, trains a representation and policies, evaluates, and reports.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use equibridge_e2e::*;
use std::path::Path;
use std::time::Duration;

fn config(dir: &Path) -> std::path::PathBuf {
    let cfg = r#"
name = "examples"
families = ["ground"]
seeds = [0]
share_representation = true
setups = ["center", "equivariant"]
device = "cpu"
threads = 1
[themes.ground]
representation = "corridor"
policy = "corridor"
[model]
variant = "quick"
[representation.train]
epochs = 1
quiet = true
[policy]
epochs = 2
quiet = true
[collect]
routes = [1, 2]
steps = 60
[dagger]
iterations = 0
[eval]
routes = [101]
steps = 40
[sims]
discovery_timeout_s = 30.0
"#;
    let p = dir.join("examples.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

#[test]
fn a_learner_runs_on_the_example_simulators() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = prefix("examples");
    let port = free_port();
    let run_dir = tmp.path().join("run");
    let log = tmp.path().join("learner.log");
    let args: Vec<String> = [
        "learn",
        "--config",
        &config(tmp.path()).display().to_string(),
        "--run-dir",
        &run_dir.display().to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .chain(router_flags(&prefix, port))
    .collect();
    let mut learner = Proc::start("learner", &args, Some(&log));
    wait_port(port, Duration::from_secs(30));
    let size = ["--width", "96", "--height", "32"].map(String::from);
    let flags = client_flags(&prefix, port);
    let with = |id: &str| -> Vec<String> {
        ["--id".to_string(), id.to_string()]
            .into_iter()
            .chain(size.iter().cloned())
            .chain(flags.iter().cloned())
            .collect()
    };
    let rust_bin = root().join("target/release/corridor-sim");
    assert!(
        rust_bin.exists(),
        "{} is missing: run scripts/test",
        rust_bin.display()
    );
    let _rust = Proc::start_program(
        "rust corridor",
        &rust_bin.display().to_string(),
        &with("corridor-rs"),
        Some(&tmp.path().join("rust-sim.log")),
    );
    let python = root().join(".venv/bin/python");
    assert!(
        python.exists(),
        "{} is missing: run scripts/setup",
        python.display()
    );
    let script = root().join("examples/python-sim/corridor_sim.py");
    let py_args: Vec<String> = std::iter::once(script.display().to_string())
        .chain(with("corridor-py"))
        .collect();
    let _python = Proc::start_program(
        "python corridor",
        &python.display().to_string(),
        &py_args,
        Some(&tmp.path().join("python-sim.log")),
    );

    let ok = learner.wait(Duration::from_secs(600));
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert_eq!(ok, Some(true), "learner failed:\n{text}");
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("results.json")).unwrap())
            .unwrap();
    let rows = results["rows"].as_array().unwrap();
    for setup in ["center", "equivariant"] {
        let row = rows
            .iter()
            .find(|r| r["setup"] == setup)
            .unwrap_or_else(|| panic!("no {setup} row in {results}"));
        let eps = row["episodes"].as_array().unwrap();
        assert!(!eps.is_empty(), "{setup}: no evaluation episode");
        assert!(row["mean_cte_m"].as_f64().unwrap().is_finite());
    }
    // Both simulators served the collection: the dataset names them (the held-out frames of
    // the open-loop measurement are a dataset of their own, a few episodes only).
    let data = std::fs::read_dir(run_dir.join("data"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.is_dir() && !p.to_string_lossy().ends_with("-heldout"))
        .expect("a dataset directory");
    let (ok, info) = dataset_cmd("info", &data);
    assert!(ok, "{info}");
    for id in ["corridor-rs", "corridor-py"] {
        assert!(info.contains(id), "{id} is not in the dataset:\n{info}");
    }
    assert!(run_dir.join("report.md").exists());
}
