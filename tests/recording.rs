//! Record, replay, train: a learner run on a built-in simulator records itself (`--record`)
//! while a separate `equibridge record` process records the same traffic and is then killed;
//! the recording, served by `equibridge replay`, feeds a second learner run whose datasets must
//! equal the live run's sample for sample. Cut and foreign files are read or refused as
//! documented.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use equibridge_e2e::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn config(dir: &Path) -> PathBuf {
    let cfg = r#"
name = "recording"
families = ["ground"]
seeds = [0]
share_representation = true
setups = ["center", "equivariant"]
in_distribution_row = false
device = "cpu"
threads = 1
[model]
variant = "quick"
[representation.train]
epochs = 1
quiet = true
[representation.map_fit]
epochs = 1
[policy]
epochs = 2
quiet = true
[collect]
routes = [1, 2]
steps = 40
[dagger]
iterations = 0
[eval]
routes = [101]
steps = 30
[sims]
per_family = 1
discovery_timeout_s = 30.0
"#;
    let p = dir.join("recording.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

/// `equibridge ARGS FLAGS` (`equibridge-sim` when `host`), logging to `dir/NAME.log`.
fn start(dir: &Path, name: &str, host: bool, args: &[&str], flags: Vec<String>) -> Proc {
    let program = if host { sim_host_bin() } else { bin() };
    let all: Vec<String> = args.iter().map(|s| s.to_string()).chain(flags).collect();
    Proc::start_program(
        name,
        &program.display().to_string(),
        &all,
        Some(&dir.join(format!("{name}.log"))),
    )
}

/// A learner on `cfg` writing `run`, routing for the others on `port`.
fn learn(
    name: &str,
    dir: &Path,
    cfg: &Path,
    run: &Path,
    prefix: &str,
    port: u16,
    extra: &[&str],
) -> Proc {
    let (cfg, run) = (cfg.display().to_string(), run.display().to_string());
    let args: Vec<&str> = ["learn", "--config", &cfg, "--run-dir", &run]
        .into_iter()
        .chain(extra.iter().copied())
        .collect();
    start(dir, name, false, &args, router_flags(prefix, port))
}

/// `equibridge replay FILE --list`: success and what it printed (stdout, then stderr).
fn list(file: &Path) -> (bool, String) {
    let out = Command::new(sim_host_bin())
        .args(["replay", &file.display().to_string(), "--list"])
        .output()
        .unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

fn datasets(run: &Path) -> Vec<PathBuf> {
    let mut d: Vec<PathBuf> = std::fs::read_dir(run.join("data"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    d.sort();
    d
}

#[test]
fn a_recorded_run_replays_into_the_same_datasets() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let live_mcap = dir.join("live.mcap");
    let killed_mcap = dir.join("killed.mcap");

    // 1. Live: a learner that records itself, a separate recorder, one built-in simulator.
    let (prefix1, port) = (prefix("record-live"), free_port());
    let run1 = dir.join("run-live");
    let mut learner = learn(
        "learner-live",
        dir,
        &config(dir),
        &run1,
        &prefix1,
        port,
        &["--record", &live_mcap.display().to_string()],
    );
    wait_port(port, Duration::from_secs(30));
    let mut recorder = start(
        dir,
        "recorder",
        true,
        &["record", "-o", &killed_mcap.display().to_string()],
        client_flags(&prefix1, port),
    );
    std::thread::sleep(Duration::from_secs(2));
    let sim = start(
        dir,
        "sim",
        true,
        &[
            "sim", "--family", "ground", "--id", "live-0", "--width", "96", "--height", "32",
        ],
        client_flags(&prefix1, port),
    );
    let ok = learner.wait(Duration::from_secs(600));
    let log = std::fs::read_to_string(dir.join("learner-live.log")).unwrap_or_default();
    assert_eq!(ok, Some(true), "live learner failed:\n{log}");
    // A crash, not a close: SIGKILL.
    recorder.kill();
    drop(sim);

    // 2. What the files hold.
    let (ok, text) = list(&live_mcap);
    assert!(ok, "{text}");
    assert!(text.contains("live-0: ground builtin-ground"), "{text}");
    for route in [
        "route 1 rural",
        "route 2 rural",
        "route 1 urban",
        "route 2 urban",
        "route 101 urban",
    ] {
        assert!(text.contains(route), "no {route} in\n{text}");
    }
    assert!(!text.contains("cut short"), "{text}");
    let (ok, killed) = list(&killed_mcap);
    assert!(ok, "a killed recorder's file must stay readable:\n{killed}");
    assert!(killed.contains("cut short"), "{killed}");
    // Every whole episode the killed recorder kept is in the learner's own recording.
    let whole = |t: &str| -> Vec<String> {
        t.lines()
            .filter(|l| l.trim_start().starts_with("episode") && !l.contains("incomplete"))
            .map(|l| l.trim().to_string())
            .collect()
    };
    let kept = whole(&killed);
    assert!(
        kept.len() >= 4,
        "the killed recorder kept {} whole episodes:\n{killed}",
        kept.len()
    );
    for e in &kept {
        assert!(
            whole(&text).contains(e),
            "{e} is not in the learner's recording:\n{text}"
        );
    }

    // 3. Cut and foreign files.
    let bytes = std::fs::read(&live_mcap).unwrap();
    let half = dir.join("half.mcap");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let (ok, cut) = list(&half);
    assert!(ok, "{cut}");
    assert!(cut.contains("cut short at byte"), "{cut}");
    let foreign = dir.join("foreign.mcap");
    std::fs::write(&foreign, b"PK\x03\x04 not an mcap file at all").unwrap();
    let (ok, err) = list(&foreign);
    assert!(!ok);
    assert!(
        err.contains(&foreign.display().to_string()) && err.contains("at byte 0"),
        "{err}"
    );
    let mut other = bytes.clone();
    // The header's profile string starts 4 bytes into its body (after its length).
    let at = other.windows(10).position(|w| w == b"equibridge").unwrap();
    other[at..at + 10].copy_from_slice(b"ros2xxxxxx");
    let other_profile = dir.join("other.mcap");
    std::fs::write(&other_profile, &other).unwrap();
    let (ok, err) = list(&other_profile);
    assert!(
        !ok && err.contains("not an equibridge recording") && err.contains("at byte 8"),
        "{err}"
    );

    // 4. Replay: the recording as the only simulator of a new learner run.
    let m = live_mcap.display().to_string();
    let (ok, log2, run2) = learn_from_replay(
        dir,
        &config(dir),
        "learner-replay",
        "run-replay",
        &[&m, "--sim", "live-0", "--id", "replay-0"],
        "record-replay",
    );
    assert_eq!(ok, Some(true), "replay learner failed:\n{log2}");

    // The same datasets, sample for sample, and a trained, evaluated run.
    let (d1, d2) = (datasets(&run1), datasets(&run2));
    assert_eq!(
        d1.iter()
            .map(|p| p.file_name().unwrap().to_owned())
            .collect::<Vec<_>>(),
        d2.iter()
            .map(|p| p.file_name().unwrap().to_owned())
            .collect::<Vec<_>>()
    );
    assert!(d1.len() >= 2, "{d1:?}");
    for (a, b) in d1.iter().zip(&d2) {
        let out = Command::new(bin())
            .args([
                "dataset",
                "diff",
                &a.display().to_string(),
                &b.display().to_string(),
            ])
            .output()
            .unwrap();
        let said = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "{said}");
        // Two routes of 40 steps collected; the held-out route's 30 steps for the open loop.
        let n = if a.to_string_lossy().ends_with("-heldout") {
            31
        } else {
            82
        };
        assert!(said.contains(&format!("equal: {n} samples")), "{said}");
        let (_, info) = dataset_cmd("info", b);
        assert!(info.contains("replay-0"), "{info}");
    }
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run2.join("results.json")).unwrap()).unwrap();
    let rows = results["rows"].as_array().unwrap();
    // center, equivariant and the expert's own row.
    assert_eq!(rows.len(), 3, "{results}");
    for r in rows {
        assert!(r["mean_cte_m"].as_f64().unwrap().is_finite(), "{r}");
    }

    // 5. Drive: the live run's equivariant policy, exported to one file, drives a fresh
    // simulator on a bridge of its own.
    let pdir = run1.join("models/policy-ground-equivariant-s0");
    assert!(
        pdir.join("policy.json").exists(),
        "the run saved no policy in {}",
        pdir.display()
    );
    let file = dir.join("policy.safetensors");
    let out = Command::new(bin())
        .args([
            "drive",
            &pdir.display().to_string(),
            "--export",
            &file.display().to_string(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (prefix3, port3) = (prefix("record-drive"), free_port());
    let mut drive = start(
        dir,
        "drive",
        false,
        &[
            "drive",
            &file.display().to_string(),
            "--routes",
            "301,302",
            "--steps",
            "50",
        ],
        router_flags(&prefix3, port3),
    );
    let drive_log = dir.join("drive.log");
    wait_port(port3, Duration::from_secs(30));
    let _sim3 = start(
        dir,
        "sim3",
        true,
        &[
            "sim", "--family", "ground", "--id", "drive-0", "--width", "96", "--height", "32",
        ],
        client_flags(&prefix3, port3),
    );
    let ok = drive.wait(Duration::from_secs(180));
    let text = std::fs::read_to_string(&drive_log).unwrap_or_default();
    assert_eq!(ok, Some(true), "drive failed:\n{text}");
    for route in [
        "| 301 | drive-0 | 50 |",
        "| 302 | drive-0 | 50 |",
        "| all |",
    ] {
        assert!(text.contains(route), "no {route:?} in\n{text}");
    }
}

/// Writes robot logs for `cams` (30 steps, two episodes) under `dir/robot/` and imports them
/// into `dir/robot.mcap` (simulator `husky`), which it returns.
fn import_robot_logs(dir: &Path, cams: &[&str]) -> PathBuf {
    let logs = dir.join("robot");
    for (c, cam) in cams.iter().enumerate() {
        std::fs::create_dir_all(logs.join(cam)).unwrap();
        for k in 0..30u32 {
            // A bright vertical band that moves with the camera and the step.
            let img = image::RgbImage::from_fn(96, 32, |x, y| {
                let band = (x + 8 * c as u32 + k) % 96 < 12;
                let v = if band { 230 } else { (40 + y * 3) as u8 as u32 };
                image::Rgb([v as u8, (v / 2) as u8, (255 - v) as u8])
            });
            img.save(logs.join(cam).join(format!("{k:04}.png")))
                .unwrap();
        }
    }
    let csv: String = std::iter::once("episode,steering\n".to_string())
        .chain((0..30).map(|k| format!("{},{:.3}\n", k / 15, 0.02 * (k % 15) as f32 - 0.1)))
        .collect();
    std::fs::write(logs.join("actions.csv"), csv).unwrap();
    let mcap = dir.join("robot.mcap");
    let offsets = [("left", "0.25"), ("center", "0"), ("right", "-0.25")];
    let mut cmd = Command::new(sim_host_bin());
    cmd.args([
        "import",
        &logs.display().to_string(),
        "-o",
        &mcap.display().to_string(),
    ]);
    for (name, y) in offsets.iter().filter(|(n, _)| cams.contains(n)) {
        cmd.args(["--camera", &format!("{name}:{y}")]);
    }
    if cams.contains(&"left") {
        cmd.args(["--correction", "left:0.05"]);
    }
    if cams.contains(&"right") {
        cmd.args(["--correction", "right:-0.05"]);
    }
    let out = cmd.args(["--id", "husky"]).output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(said.contains("2 episode(s), 30 steps"), "{said}");
    mcap
}

/// The learner config the robot tests run: collect episode 0 of theme "real", evaluate on 1.
const ROBOT_CONFIG: &str = r#"
name = "robot"
families = ["ground"]
seeds = [0]
share_representation = true
setups = ["center", "equivariant"]
in_distribution_row = false
device = "cpu"
threads = 1
[themes.ground]
representation = "real"
policy = "real"
[model]
variant = "quick"
[representation.train]
epochs = 1
quiet = true
[policy]
epochs = 1
quiet = true
[collect]
routes = [0]
steps = 14
[dagger]
iterations = 0
routes = [7]
[eval]
routes = [1]
steps = 14
[sims]
discovery_timeout_s = 8.0
"#;

/// A learner on `cfg` (log `NAME.log`, run dir `dir/RUN`) whose only simulators are `replay
/// ARGS` (log `replay.log`); returns whether it succeeded, its log and the replay's, its run dir.
fn learn_from_replay(
    dir: &Path,
    cfg: &Path,
    name: &str,
    run: &str,
    replay: &[&str],
    tag: &str,
) -> (Option<bool>, String, PathBuf) {
    let (prefix, port) = (prefix(tag), free_port());
    let run = dir.join(run);
    let mut learner = learn(name, dir, cfg, &run, &prefix, port, &[]);
    wait_port(port, Duration::from_secs(30));
    let args: Vec<&str> = std::iter::once("replay")
        .chain(replay.iter().copied())
        .collect();
    let _replay = start(dir, "replay", true, &args, client_flags(&prefix, port));
    let ok = learner.wait(Duration::from_secs(600));
    let log = std::fs::read_to_string(dir.join(format!("{name}.log"))).unwrap_or_default();
    let rlog = std::fs::read_to_string(dir.join("replay.log")).unwrap_or_default();
    (ok, format!("{log}\nreplay:\n{rlog}"), run)
}

/// [`learn_from_replay`] of `mcap` on [`ROBOT_CONFIG`].
fn learn_from_robot_replay(dir: &Path, mcap: &Path, tag: &str) -> (Option<bool>, String, PathBuf) {
    std::fs::write(dir.join("robot.toml"), ROBOT_CONFIG).unwrap();
    let m = mcap.display().to_string();
    learn_from_replay(
        dir,
        &dir.join("robot.toml"),
        "learner",
        "run",
        &[&m, "--id", "replay-husky"],
        tag,
    )
}

/// Robot logs (a folder of camera images and an action CSV) imported, replayed, and learned
/// from by a real learner run.
#[test]
fn robot_logs_import_and_a_learner_trains_from_them() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mcap = import_robot_logs(dir, &["left", "center", "right"]);
    let (ok, log, run) = learn_from_robot_replay(dir, &mcap, "robot-import");
    assert_eq!(ok, Some(true), "learner failed:\n{log}");
    // 15 imported steps of episode 0, every camera, with the declared corrections.
    let data = run.join("data/ground-real");
    assert_eq!(count_samples(&data), 15);
    let (_, info) = dataset_cmd("info", &data);
    assert!(
        info.contains("replay-husky") && info.contains("left"),
        "{info}"
    );
    assert!(run.join("models/rep-ground-real-s0.ot").exists());
    assert!(run
        .join("models/policy-ground-equivariant-s0/policy.json")
        .exists());
}

/// A recording whose rig is not the learner's (two cameras where the config asks for three) is
/// refused before any sample is written, and the learner says why.
#[test]
fn a_recording_with_another_rig_is_refused_before_any_sample() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mcap = import_robot_logs(dir, &["left", "center"]);
    let (ok, log, run) = learn_from_robot_replay(dir, &mcap, "robot-refused");
    assert_eq!(ok, Some(false), "the learner must fail:\n{log}");
    assert!(
        log.contains(r#"no ground simulator has the cameras ["left", "center", "right"]"#),
        "{log}"
    );
    let data = run.join("data/ground-real");
    assert!(
        !data.exists() || count_samples(&data) == 0,
        "samples were written"
    );
}
