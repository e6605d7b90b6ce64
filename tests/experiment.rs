//! The whole experiment with every node in its own process over real Zenoh: a learner and
//! simulator processes; a simulator killed mid-episode; a parameter set during the run; a
//! learner killed and restarted on its run directory.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use bridge::codec::{self, Limits};
use bridge::{KeySpace, SimKey};
use equibridge_e2e::*;
use std::path::Path;
use std::time::{Duration, Instant};

const SETUPS: [&str; 6] = [
    "center",
    "equivariant",
    "all-cameras",
    "noise-0.1",
    "random-map",
    "translation-map",
];

/// Every map a run measures on the policy theme: learned and translation, as fitted and carried
/// by each alignment.
const TRANSFER_MAPS: [&str; 12] = [
    "learned",
    "translation",
    "learned-aligned",
    "translation-aligned",
    "learned-covariance",
    "translation-covariance",
    "learned-motion",
    "translation-motion",
    "learned-mean",
    "translation-mean",
    "learned-direction",
    "translation-direction",
];

fn tiny_config(dir: &Path, collect_steps: u32) -> std::path::PathBuf {
    let cfg = format!(
        r#"
name = "tiny"
families = ["ground"]
seeds = [0]
share_representation = true
setups = ["center", "equivariant", "all-cameras", "noise-0.1", "random-map", "translation-map"]
device = "cpu"
threads = 1
[model]
variant = "quick"
[representation.train]
epochs = 1
quiet = true
[policy]
epochs = 3
quiet = true
[collect]
routes = [1, 2]
steps = {collect_steps}
[dagger]
iterations = 1
routes = [3]
steps = 40
[eval]
routes = [101]
steps = 40
[sims]
per_family = 2
discovery_timeout_s = 20.0
"#
    );
    let p = dir.join("tiny.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

fn learner_args(config: &Path, run_dir: &Path, flags: &[String]) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "learn".into(),
        "--config".into(),
        config.display().to_string(),
        "--run-dir".into(),
        run_dir.display().to_string(),
    ];
    a.extend_from_slice(flags);
    a
}

fn results(run_dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run_dir.join("results.json")).expect("results.json written");
    serde_json::from_str(&text).unwrap()
}

/// Every setup has a row at iterations 0 and 1, and each row is a real evaluation: one episode
/// per held-out route, each with steps, a finite cross-track error and autonomy in [0, 100].
fn assert_every_setup(r: &serde_json::Value, eval_routes: usize, eval_steps: u64) {
    let rows = r["rows"].as_array().unwrap();
    for s in SETUPS.iter().chain(["equivariant-in-dist"].iter()) {
        for it in 0..=1 {
            let row = rows
                .iter()
                .find(|row| {
                    row["setup"] == *s && row["iteration"] == it && row["family"] == "ground"
                })
                .unwrap_or_else(|| panic!("no row for {s} at iteration {it}"));
            let eps = row["episodes"].as_array().unwrap();
            assert_eq!(eps.len(), eval_routes, "{s} it {it}: episodes");
            for e in eps {
                let steps = e["steps"].as_u64().unwrap();
                assert!(
                    (1..=eval_steps).contains(&steps),
                    "{s} it {it}: {steps} steps"
                );
                assert!(e["mean_cte_m"].as_f64().unwrap().is_finite(), "{s}: {e}");
            }
            let autonomy = row["autonomy_pct"].as_f64().unwrap();
            assert!(
                (0.0..=100.0).contains(&autonomy),
                "{s} it {it}: autonomy {autonomy}"
            );
            assert!(row["mean_cte_m"].as_f64().unwrap().is_finite());
        }
    }
}

/// The expert's row: on every held-out route at every iteration, the same each time (the
/// evaluation is deterministic), and pushed off the path as the policies are (its undisturbed
/// cross-track error on the same route is in the held-out dataset). Every policy row measured
/// open loop on those frames, and the report shows it.
fn assert_expert_row_and_open_loop(r: &serde_json::Value, run_dir: &Path, report: &str) {
    let rows = r["rows"].as_array().unwrap();
    let expert: Vec<&serde_json::Value> = rows.iter().filter(|x| x["setup"] == "expert").collect();
    assert_eq!(expert.len(), 2, "one expert row per iteration");
    assert_eq!(expert[0]["episodes"].as_array().unwrap().len(), 1);
    let cte = |x: &serde_json::Value| x["mean_cte_m"].as_f64().unwrap();
    assert_eq!(cte(expert[0]), cte(expert[1]), "the expert's rows differ");
    let heldout = run_dir.join("data/ground-urban-heldout");
    assert_eq!(count_samples(&heldout), 41, "40 steps and the last frame");
    let (ok, info) = dataset_cmd("info", &heldout);
    assert!(ok, "{info}");
    let undisturbed: f64 = info
        .lines()
        .find_map(|l| l.strip_prefix("cross-track error: mean "))
        .and_then(|l| l.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no cross-track error in {info}"));
    assert!(
        cte(expert[0]) > undisturbed + 0.05,
        "pushed expert {} m vs undisturbed {undisturbed} m",
        cte(expert[0])
    );
    let mut sided = 0;
    for row in rows.iter().filter(|x| x["setup"] != "expert") {
        let o = &row["open_loop"];
        assert_eq!(o["frames"], 41, "{}: {o}", row["setup"]);
        // The setups with rows for the other cameras: their answer to parts of the shifts.
        if let Some(side) = o.get("side").filter(|s| !s.is_null()) {
            sided += 1;
            for key in ["part_predicted", "part_real"] {
                let parts = side[key].as_array().unwrap();
                assert_eq!(parts.len(), 2, "{}: {side}", row["setup"]);
                assert!(
                    parts[1][0][0].as_f64().is_some_and(f64::is_finite),
                    "{side}"
                );
            }
        }
        let declared = o["declared"].as_array().unwrap();
        // left, center, right: the left camera's correction steers right (+), the right's left.
        assert!(declared[0][0].as_f64().unwrap() > 0.0, "{o}");
        assert_eq!(declared[1][0].as_f64(), Some(0.0), "{o}");
        assert!(declared[2][0].as_f64().unwrap() < 0.0, "{o}");
        assert_eq!(o["response"][1][0].as_f64(), Some(0.0), "{o}");
        for v in [
            &o["response"][0][0],
            &o["response"][2][0],
            &o["center_rmse"][0],
        ] {
            assert!(v.as_f64().is_some_and(f64::is_finite), "{o}");
        }
    }
    assert!(
        report.contains("### Open loop on held-out expert frames"),
        "{report}"
    );
    assert!(sided > 0, "no setup answered its side rows");
    assert!(
        report.contains("| predicted left | real left |"),
        "no table of the parts of a shift: {report}"
    );
    // The rural maps, learned and translation, as fitted and aligned both ways, on the urban
    // data: both side cameras.
    let transfer = r["map_transfer"].as_array().unwrap();
    for map in TRANSFER_MAPS {
        let got: Vec<&serde_json::Value> = transfer.iter().filter(|m| m["map"] == map).collect();
        assert_eq!(got.len(), 2, "{map}: {transfer:?}");
        for m in got {
            assert_eq!(m["fitted_in"], "rural");
            assert_eq!(m["measured_in"], "urban");
            assert!(
                m["ratio"]
                    .as_f64()
                    .is_some_and(|x| x.is_finite() && x > 0.0),
                "{m}"
            );
        }
    }
    assert!(report.contains("(shift ratio"), "{report}");
    assert!(report.contains("| expert |"), "{report}");
}

/// `equibridge dataset transfer` on the run's own data and representation prints, for the whole
/// target, the map-transfer figures the run wrote to `results.json`, and with `--feature-maps`
/// a row for feature-space maps fitted on the source.
fn assert_transfer_reproduces_the_run(r: &serde_json::Value, run_dir: &Path) {
    let path = |p: &str| run_dir.join(p).display().to_string();
    let text = equibridge_ok([
        "dataset".to_string(),
        "transfer".into(),
        path("data/ground-urban"),
        "--model".into(),
        path("models/rep-ground-rural-s0.ot"),
        "--source".into(),
        path("data/ground-rural"),
        "--config".into(),
        path("config.toml"),
        "--feature-maps".into(),
    ]);
    let whole: Vec<&str> = text
        .lines()
        .skip_while(|l| *l != "whole target")
        .take_while(|l| !l.is_empty())
        .collect();
    let transfer = r["map_transfer"].as_array().unwrap();
    for map in TRANSFER_MAPS {
        let want: Vec<String> = transfer
            .iter()
            .filter(|m| m["map"] == map)
            .map(|m| format!("{:.2}", m["ratio"].as_f64().unwrap()))
            .collect();
        let line = whole
            .iter()
            .find(|l| l.split_whitespace().next() == Some(map))
            .unwrap_or_else(|| panic!("no {map} row in {text}"));
        // Each camera's cell is "ratio (cos c, ×l)": four words.
        let got: Vec<&str> = line.split_whitespace().skip(1).step_by(4).collect();
        assert_eq!(got, want, "{map}: {text}");
    }
    assert!(text.contains("\nroute 1 ("), "{text}");
    assert!(
        whole
            .iter()
            .any(|l| l.split_whitespace().next() == Some("warp")),
        "no warp row in {text}"
    );
}

/// `equibridge compare` on the run and a copy of its results in which every equivariant
/// episode went 0.1 m wider: that setup moves by exactly +0.100, every other by nothing.
fn assert_compare_pairs_the_runs_episodes(r: &serde_json::Value, run_dir: &Path) {
    let mut changed = r.clone();
    for row in changed["rows"].as_array_mut().unwrap() {
        if row["setup"] == "equivariant" {
            for e in row["episodes"].as_array_mut().unwrap() {
                e["mean_cte_m"] = (e["mean_cte_m"].as_f64().unwrap() + 0.1).into();
            }
        }
    }
    let other = tempfile::tempdir().unwrap();
    let file = other.path().join("changed.json");
    std::fs::write(&file, serde_json::to_vec(&changed).unwrap()).unwrap();
    let os = std::ffi::OsStr::new;
    let text = equibridge_ok([
        os("compare"),
        run_dir.as_os_str(),
        file.as_os_str(),
        os("--family"),
        os("ground"),
        os("--resamples"),
        os("200"),
    ]);
    let rows: Vec<Vec<&str>> = text
        .lines()
        .filter(|l| l.starts_with("| ground |"))
        .map(|l| l.split('|').map(str::trim).collect())
        .collect();
    assert!(rows.len() >= 4, "{text}");
    for cells in &rows {
        let want = if cells[3] == "equivariant" {
            "**+0.100 [+0.100, +0.100]**"
        } else {
            "+0.000 [+0.000, +0.000]"
        };
        assert_eq!(cells[7], want, "{text}");
    }
    assert!(rows.iter().any(|c| c[3] == "equivariant"), "{text}");
    assert!(text.contains("of the center → all-cameras gap"), "{text}");
}

#[test]
fn run_over_processes_survives_a_killed_simulator_and_records_a_param_set() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = prefix("run");
    let port = free_port();
    let config = tiny_config(tmp.path(), 150);
    let run_dir = tmp.path().join("run");
    let log = tmp.path().join("learner.log");
    // Pushes on the held-out routes: the expert's own row must meet them too.
    let mut flags = router_flags(&prefix, port);
    for s in [
        "eval.disturbance.interval_s=2",
        "eval.disturbance.magnitude=0.3",
    ] {
        flags.extend(["--set".to_string(), s.to_string()]);
    }
    let mut learner = Proc::start(
        "learner",
        &learner_args(&config, &run_dir, &flags),
        Some(&log),
    );
    wait_port(port, Duration::from_secs(30));
    let flags = client_flags(&prefix, port);
    let mut victim = start_sims("ground", "victim", 1, &flags, None);
    let _survivor = start_sims("ground", "survivor", 1, &flags, None);

    // Kill the victim process once it is provably mid-episode.
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let s = client_args(&prefix, port).open().await.unwrap_or_else(|e| {
            panic!(
                "joining the learner's network: {e}\nlearner log:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            )
        });
        let ks = KeySpace::new(&prefix).unwrap();
        let id = bridge::NodeId::new("victim").unwrap();
        let mut frames = bridge::pubsub::subscribe_bounded(&s, ks.sim(&id, SimKey::Frames), 1024)
            .await
            .unwrap();
        loop {
            let r = tokio::time::timeout(Duration::from_secs(60), frames.rx.recv())
                .await
                .expect("victim frames")
                .unwrap();
            let bytes = r.bytes();
            let b = codec::decode_frame_bundle(&bytes, Some("victim"), None, &Limits::default())
                .unwrap();
            if b.step >= 10 && !b.done {
                victim.kill();
                break;
            }
        }
        // A live parameter set over Zenoh by a real `equibridge params set` process.
        let mut args = vec![
            "params".to_string(),
            "set".into(),
            "learner/lr".into(),
            "0.002".into(),
        ];
        args.extend(client_flags(&prefix, port));
        let out = std::process::Command::new(bin())
            .args(&args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "params set failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(String::from_utf8_lossy(&out.stdout).contains("learner/lr = 0.002"));
    });

    assert_eq!(
        learner.wait(Duration::from_secs(400)),
        Some(true),
        "learner failed:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    let r = results(&run_dir);
    assert_every_setup(&r, 1, 40);
    // The killed simulator's episode was collected again on the survivor: whole episodes only.
    for theme in ["rural", "urban"] {
        let d = run_dir.join("data").join(format!("ground-{theme}"));
        assert_eq!(count_samples(&d), 2 * 151, "{theme}: samples");
    }
    // The live `lr` was applied to the policies trained after it, not only recorded.
    assert_eq!(
        r["config"]["policy"]["adam"]["lr"].as_f64(),
        Some(0.002),
        "{}",
        r["config"]
    );
    let changes = r["param_changes"].as_array().unwrap();
    assert!(
        changes
            .iter()
            .any(|c| c["name"] == "lr" && c["value"] == "0.002"),
        "{changes:?}"
    );
    let report = std::fs::read_to_string(run_dir.join("report.md")).unwrap();
    assert!(report.contains("| lr | 0.002 |"), "{report}");
    assert_expert_row_and_open_loop(&r, &run_dir, &report);
    assert!(
        report.contains("Reconstructions on `rural` images"),
        "{report}"
    );
    // The decoder's error split by scale, before and after training.
    assert!(
        report.contains(
            "| the images' 4×4 block means: share of the spread; decoder error / their spread |"
        ),
        "{report}"
    );
    let log = std::fs::read_to_string(&log).unwrap();
    assert!(
        log.contains("episode lost with its simulator"),
        "the kill did not hit an episode:\n{log}"
    );
    // The maps were fitted to the frozen encoder: one measured ratio per side camera before and
    // after, each finite and positive, and the kept epoch one that ran.
    let fit: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("models/rep-ground-rural-s0-map-fit.json")).unwrap(),
    )
    .unwrap();
    for k in ["ratio_before", "ratio_after"] {
        let v = fit[k].as_array().unwrap();
        assert_eq!(v.len(), 2, "{k}: {fit}");
        assert!(
            v.iter()
                .all(|x| x.as_f64().is_some_and(|x| x.is_finite() && x > 0.0)),
            "{fit}"
        );
    }
    assert!(fit["steps"].as_u64().unwrap() > 0, "{fit}");
    assert_transfer_reproduces_the_run(&r, &run_dir);
    assert_compare_pairs_the_runs_episodes(&r, &run_dir);
    for png in [
        "cte_ground.png",
        "trajectory_ground.png",
        "reconstructions_ground.png",
    ] {
        assert!(run_dir.join(png).exists(), "{png} missing");
    }
}

#[test]
fn learner_killed_mid_run_resumes_with_its_dataset_intact() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = prefix("resume");
    let port = free_port();
    let config = tiny_config(tmp.path(), 60);
    let run_dir = tmp.path().join("run");
    let _sims = start_sims(
        "ground",
        "r",
        2,
        &zenoh_flags(&prefix, Some(port), &[]),
        None,
    );
    let flags = zenoh_flags(&prefix, None, &[port]);
    let log1 = tmp.path().join("learner1.log");
    let mut first = Proc::start(
        "learner",
        &learner_args(&config, &run_dir, &flags),
        Some(&log1),
    );
    // Kill it once some evaluation rows are durable but the run is not finished.
    wait_until("the first evaluation row", Duration::from_secs(300), || {
        std::fs::read_to_string(run_dir.join("state.json"))
            .map(|s| s.contains("\"iteration\""))
            .unwrap_or(false)
    });
    first.kill();
    assert!(
        !run_dir.join("results.json").exists(),
        "the run finished before the kill"
    );
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("state.json")).unwrap())
            .unwrap();
    let rows_before = state["rows"].as_object().unwrap().len();
    let collected_before = state["collected"].as_array().unwrap().len();

    let log2 = resume_learner(tmp.path(), &config, &run_dir, &flags);
    assert!(log2.contains("resuming run"), "{log2}");
    assert!(
        !log2.contains("collecting expert demonstrations"),
        "collection ran again:\n{log2}"
    );
    let r = results(&run_dir);
    assert_every_setup(&r, 1, 40);
    assert!(r["rows"].as_array().unwrap().len() > rows_before);
    // The report's wall time covers the killed invocation too.
    let report = std::fs::read_to_string(run_dir.join("report.md")).unwrap();
    assert!(
        report.contains(" over 2 invocations, this one "),
        "{report}"
    );
    assert_eq!(
        collected_before, 5,
        "both themes' two routes and the held-out route were collected before the kill"
    );
    // The expert datasets hold exactly the collected episodes: 2 routes × 61 bundles each.
    let r = r["config"]["collect"]["steps"].as_u64().unwrap() + 1;
    for theme in ["urban", "rural"] {
        let d = run_dir.join("data").join(format!("ground-{theme}"));
        assert!(d.exists());
        let n = count_samples(&d);
        assert_eq!(n, 2 * r as usize, "{theme} dataset has {n} samples");
    }
}

/// Starts a second learner on `run_dir` (after the first was killed), waits for it to finish
/// successfully, and returns its log.
fn resume_learner(tmp: &Path, config: &Path, run_dir: &Path, flags: &[String]) -> String {
    let log = tmp.join("learner2.log");
    let mut second = Proc::start("learner", &learner_args(config, run_dir, flags), Some(&log));
    assert_eq!(
        second.wait(Duration::from_secs(400)),
        Some(true),
        "resumed learner failed:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    std::fs::read_to_string(&log).unwrap()
}

/// SIGKILL between an episode's commit and the learner's record of it in `state.json`: the
/// resumed learner finds the episode in the dataset (its chunk carries the job key) and does not
/// collect it again. Three routes on two simulators, so the kill lands while the third runs.
#[test]
fn learner_killed_between_commit_and_state_never_duplicates_an_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = prefix("exactly-once");
    let port = free_port();
    // Episodes long enough (401 bundles, about one second) that the kill, polled every 20 ms,
    // lands while the third route still runs.
    let config = tiny_config(tmp.path(), 400);
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("routes = [1, 2]\n", "routes = [1, 2, 3]\n")
        .replace(
            "setups = [\"center\", \"equivariant\", \"all-cameras\", \"noise-0.1\", \"random-map\", \"translation-map\"]",
            "setups = [\"center\"]",
        );
    std::fs::write(&config, text).unwrap();
    let run_dir = tmp.path().join("run");
    let _sims = start_sims(
        "ground",
        "x",
        2,
        &zenoh_flags(&prefix, Some(port), &[]),
        None,
    );
    let flags = zenoh_flags(&prefix, None, &[port]);
    let urban = run_dir.join("data").join("ground-urban");
    let chunks = |d: &Path| {
        std::fs::read_dir(d.join("chunks"))
            .map(|r| {
                r.filter_map(|e| e.ok())
                    .filter(|e| e.path().extension().is_some_and(|x| x == "eqc"))
                    .count()
            })
            .unwrap_or(0)
    };
    let log1 = tmp.path().join("learner1.log");
    let mut first = Proc::start(
        "learner",
        &learner_args(&config, &run_dir, &flags),
        Some(&log1),
    );
    let t0 = Instant::now();
    while chunks(&urban) < 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "no committed episode"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    first.kill();
    let state = std::fs::read_to_string(run_dir.join("state.json")).unwrap_or_default();
    assert!(
        !state.contains("collect/ground-urban"),
        "the kill came after the state was saved: nothing to test\n{state}"
    );
    let committed = chunks(&urban);
    assert!(
        (1..3).contains(&committed),
        "{committed} chunks at the kill"
    );

    let log2 = resume_learner(tmp.path(), &config, &run_dir, &flags);
    assert!(
        log2.contains("episodes already committed by an earlier invocation"),
        "{log2}"
    );
    // Exactly one chunk per route, each a whole episode of 401 bundles, and `dataset verify`
    // finds nothing wrong with any dataset of the run.
    for theme in ["urban", "rural"] {
        let d = run_dir.join("data").join(format!("ground-{theme}"));
        assert_eq!(chunks(&d), 3, "{theme}: chunks");
        assert_eq!(count_samples(&d), 3 * 401, "{theme}: samples");
    }
    for d in std::fs::read_dir(run_dir.join("data")).unwrap() {
        let d = d.unwrap().path();
        let (ok, stdout) = dataset_cmd("verify", &d);
        assert!(ok, "{}: {stdout}", d.display());
    }
    // The killed invocation counts although it died before finishing any unit.
    let report = std::fs::read_to_string(run_dir.join("report.md")).unwrap();
    assert!(report.contains(" over 2 invocations, "), "{report}");
}
