//! Several machines, emulated with Linux network namespaces (needs root and `ip netns`; the
//! test says that it is skipped otherwise): a router, a learner, a built-in simulator, a
//! MuJoCo (Python) simulator and a probe host, each in its own namespace on a bridge of its
//! own, shared memory off as between real machines, over TLS (a certificate naming the
//! router's address) with user/password and the shipped access control. The router and the
//! built-in simulator are killed and restarted mid-run. The run must complete with exactly the
//! committed episodes, a simulator-user's actions and parameter set must be refused, and a
//! learner-user's applied.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use equibridge_e2e::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const NODES: [&str; 5] = ["router", "learner", "sim", "python", "probe"];

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Namespaces `eb{tag}-{node}` with addresses 10.77.0.{k+1}/24, joined by a bridge inside a
/// switch namespace, so that nothing outside the test is touched. Deleted on drop.
struct Net {
    tag: String,
    made: Vec<String>,
}

impl Net {
    fn ns(&self, node: &str) -> String {
        format!("eb{}-{node}", self.tag)
    }

    fn new() -> Result<Net, String> {
        let tag = format!("{}", std::process::id() % 100_000);
        let mut net = Net {
            tag,
            made: Vec::new(),
        };
        let sw = net.ns("switch");
        ip(&["netns", "add", &sw])?;
        net.made.push(sw.clone());
        ip(&["-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &sw, "link", "set", "br0", "up"])?;
        for (k, node) in NODES.iter().enumerate() {
            let ns = net.ns(node);
            ip(&["netns", "add", &ns])?;
            net.made.push(ns.clone());
            let (a, b) = (format!("eb{}a{k}", net.tag), format!("eb{}b{k}", net.tag));
            ip(&["link", "add", &a, "type", "veth", "peer", "name", &b])?;
            ip(&["link", "set", &a, "netns", &ns])?;
            ip(&["link", "set", &b, "netns", &sw])?;
            ip(&["-n", &sw, "link", "set", &b, "master", "br0", "up"])?;
            let addr = format!("10.77.0.{}/24", k + 1);
            ip(&["-n", &ns, "addr", "add", &addr, "dev", &a])?;
            ip(&["-n", &ns, "link", "set", &a, "up"])?;
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        }
        Ok(net)
    }

    /// `ip netns exec NS PROGRAM ARGS` as a process (`ip` execs the program: killing the
    /// process kills the program).
    fn start(&self, node: &str, program: &str, args: &[String], log: &Path) -> Proc {
        let mut a = vec![
            "netns".to_string(),
            "exec".into(),
            self.ns(node),
            program.into(),
        ];
        a.extend_from_slice(args);
        Proc::start_program(node, "ip", &a, Some(log))
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for ns in self.made.iter().rev() {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

fn available() -> Result<(), String> {
    let uid = Command::new("id")
        .arg("-u")
        .output()
        .map_err(|e| e.to_string())?;
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        return Err("not root".into());
    }
    let probe = format!("ebprobe{}", std::process::id());
    ip(&["netns", "add", &probe])?;
    ip(&["netns", "del", &probe])
}

fn config(dir: &Path) -> PathBuf {
    let cfg = r#"
name = "multihost"
families = ["ground"]
seeds = [0]
share_representation = true
setups = ["center"]
device = "cpu"
threads = 1
[model]
variant = "quick"
[representation.train]
epochs = 2
quiet = true
[policy]
epochs = 3
quiet = true
[collect]
routes = [1, 2, 3]
steps = 120
[dagger]
iterations = 0
routes = [4]
steps = 20
[eval]
routes = [101]
steps = 60
[sims]
per_family = 2
discovery_timeout_s = 60.0
stall_timeout_s = 10.0
"#;
    let p = dir.join("multihost.toml");
    std::fs::write(&p, cfg).unwrap();
    p
}

fn chunks(run_dir: &Path) -> usize {
    let Ok(data) = std::fs::read_dir(run_dir.join("data")) else {
        return 0;
    };
    data.filter_map(|d| d.ok())
        .filter_map(|d| std::fs::read_dir(d.path().join("chunks")).ok())
        .map(|c| {
            c.filter_map(|e| e.ok())
                .filter(|e| e.path().extension().is_some_and(|x| x == "eqc"))
                .count()
        })
        .sum()
}

#[test]
fn router_learner_and_simulators_on_separate_hosts_over_tls_and_access_control() {
    if let Err(why) = available() {
        eprintln!("SKIPPED multihost: network namespaces unavailable ({why}); run as root with `ip netns`");
        return;
    }
    let python = root().join(".venv/bin/python");
    assert!(
        python.exists(),
        "{} missing: run scripts/setup",
        python.display()
    );
    let net = Net::new().expect("namespaces");
    let tmp = tempfile::tempdir().unwrap();
    // The shipped secure configs, copied with a certificate that names the router's address.
    let cfg = tmp.path().join("zenoh");
    std::fs::create_dir_all(&cfg).unwrap();
    for f in ["secure-router.json5", "secure-client.json5", "users.txt"] {
        std::fs::copy(root().join("configs/zenoh").join(f), cfg.join(f)).unwrap();
    }
    let certs = Command::new(root().join("scripts/certs"))
        .arg("10.77.0.1")
        .env("EQUIBRIDGE_CERTS_DIR", cfg.join("certs"))
        .output()
        .unwrap();
    assert!(
        certs.status.success(),
        "{}",
        String::from_utf8_lossy(&certs.stderr)
    );
    let prefix = prefix("multihost");
    let router_ep = "tls/10.77.0.1:7443".to_string();
    let common = |user: &str| -> Vec<String> {
        vec![
            "-c".into(),
            cfg.join("secure-client.json5").display().to_string(),
            "-e".into(),
            router_ep.clone(),
            "--cfg".into(),
            format!("transport/auth/usrpwd/user:\"{user}\""),
            "--cfg".into(),
            "transport/shared_memory/enabled:false".into(),
            "--prefix".into(),
            prefix.clone(),
        ]
    };
    let bin = bin().display().to_string();
    let router_args: Vec<String> = vec![
        "router".into(),
        "-c".into(),
        cfg.join("secure-router.json5").display().to_string(),
        "-l".into(),
        router_ep.clone(),
        "--cfg".into(),
        "transport/shared_memory/enabled:false".into(),
        "--prefix".into(),
        prefix.clone(),
    ];
    let logs = tmp.path();
    let mut router = net.start("router", &bin, &router_args, &logs.join("router.log"));
    let sim_args: Vec<String> = [
        "sim", "--family", "ground", "--id", "nh-0", "--width", "96", "--height", "32",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain(common("sim"))
    .collect();
    let mut sim = net.start("sim", &bin, &sim_args, &logs.join("sim.log"));
    let py_args: Vec<String> = [
        "-m",
        "equibridge_adapters.mujoco_car",
        "--id",
        "mj-0",
        "--width",
        "96",
        "--height",
        "32",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain(common("sim"))
    .collect();
    let _python = net.start(
        "python",
        &python.display().to_string(),
        &py_args,
        &logs.join("python.log"),
    );
    let run_dir = tmp.path().join("run");
    let config = config(tmp.path());
    let learn_args: Vec<String> = vec![
        "learn".into(),
        "--config".into(),
        config.display().to_string(),
        "--run-dir".into(),
        run_dir.display().to_string(),
    ]
    .into_iter()
    .chain(common("learner"))
    .collect();
    let t0 = Instant::now();
    let mut learner = net.start("learner", &bin, &learn_args, &logs.join("learner.log"));
    let log =
        |name: &str| std::fs::read_to_string(logs.join(format!("{name}.log"))).unwrap_or_default();

    // The router goes down after the first committed episode and comes back.
    wait_until(
        "the first committed episode",
        Duration::from_secs(240),
        || chunks(&run_dir) >= 1,
    );
    router.kill();
    std::thread::sleep(Duration::from_secs(2));
    let _router = net.start("router", &bin, &router_args, &logs.join("router2.log"));
    // Then the built-in simulator dies mid-run and another takes its id.
    wait_until("three committed episodes", Duration::from_secs(240), || {
        chunks(&run_dir) >= 3
    });
    sim.kill();
    std::thread::sleep(Duration::from_secs(1));
    let _sim = net.start("sim", &bin, &sim_args, &logs.join("sim2.log"));

    // Access control, from a fifth host: as "sim", actions and a parameter set are refused;
    // as "learner", both arrive.
    let probe = |user: &str| -> serde_json::Value {
        let mut a = vec![
            root().join("tests/netns_probe.py").display().to_string(),
            cfg.join("secure-client.json5").display().to_string(),
            router_ep.clone(),
            user.into(),
            prefix.clone(),
            "nh-0".into(),
        ];
        let mut args = vec![
            "netns".to_string(),
            "exec".into(),
            net.ns("probe"),
            python.display().to_string(),
        ];
        args.append(&mut a);
        let out = Command::new("ip").args(&args).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        serde_json::from_str(text.lines().last().unwrap_or("")).unwrap_or_else(|e| {
            panic!(
                "probe as {user}: {e}: {text}\n{}",
                String::from_utf8_lossy(&out.stderr)
            )
        })
    };
    let as_sim = probe("sim");
    assert!(
        as_sim["set"]
            .as_str()
            .is_some_and(|s| s.starts_with("refused")),
        "{as_sim}"
    );
    let as_tool = probe("tool");
    assert!(
        as_tool["set"]
            .as_str()
            .is_some_and(|s| s.starts_with("refused")),
        "{as_tool}"
    );
    assert!(
        as_tool["read"].is_number(),
        "a tool could not read a parameter: {as_tool}"
    );
    let as_learner = probe("learner");
    assert_eq!(as_learner["set"], 9.5, "{as_learner}");
    // Exactly the learner-user's 20 foreign-id actions reached the simulator (not the sim's,
    // not the tool's).
    assert_eq!(
        as_learner["stats"]["rejects"]["id_mismatch"], 20,
        "{as_learner}"
    );

    let ok = learner.wait(Duration::from_secs(600));
    assert_eq!(ok, Some(true), "learner failed:\n{}", log("learner"));
    let wall = t0.elapsed().as_secs_f64();
    eprintln!("multihost run: {wall:.0} s through the router with shared memory off");
    assert!(run_dir.join("report.md").exists());
    assert!(
        log("router2").contains("router ready"),
        "{}",
        log("router2")
    );
    assert!(log("sim2").contains("simulator ready"), "{}", log("sim2"));
    for line in log("learner").lines().filter(|l| {
        l.contains("lost")
            || l.contains("quarantined")
            || l.contains("left")
            || l.contains("joined")
    }) {
        eprintln!("learner: {line}");
    }
    // Whole episodes only, each route once: 3 routes x 121 bundles per theme.
    for theme in ["urban", "rural"] {
        let d = run_dir.join("data").join(format!("ground-{theme}"));
        assert_eq!(count_samples(&d), 3 * 121, "{theme}");
        let (ok, stdout) = dataset_cmd("verify", &d);
        assert!(ok && stdout.contains("clean"), "{theme}: {stdout}");
    }
}
