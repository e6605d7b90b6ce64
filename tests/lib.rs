//! Helpers for the end-to-end tests: the `equibridge` binary, child processes that are killed
//! when dropped, free ports and unique prefixes so tests can run in parallel.
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

pub mod rogue;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The `equibridge` binary: `$EQUIBRIDGE_BIN`, else the workspace's release build.
pub fn bin() -> PathBuf {
    release_bin("EQUIBRIDGE_BIN", "equibridge")
}

/// The simulator host's `equibridge-sim`: `$EQUIBRIDGE_SIM_HOST_BIN` (scripts/test builds it
/// without the learner feature, so without libtorch), else the workspace's release build.
pub fn sim_host_bin() -> PathBuf {
    release_bin("EQUIBRIDGE_SIM_HOST_BIN", "equibridge-sim")
}

/// The binary `$var` names, else `target/release/NAME`, which must exist.
fn release_bin(var: &str, name: &str) -> PathBuf {
    if let Ok(p) = std::env::var(var) {
        return PathBuf::from(p);
    }
    let p = root().join("target/release").join(name);
    assert!(p.exists(), "{} is missing: run scripts/test", p.display());
    p
}

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A prefix of its own for each test, so parallel tests never see each other's nodes.
pub fn prefix(test: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("e2e-{test}-{}-{nanos}/v1", std::process::id())
}

pub fn free_port() -> u16 {
    bridge::session::free_tcp_port().expect("a free port")
}

/// A child process killed (SIGKILL) and reaped on drop.
pub struct Proc {
    pub child: Child,
    pub name: String,
    /// Peak resident memory seen by [`Proc::wait`], MB (Linux `VmHWM`).
    pub peak_mb: f64,
}

impl Proc {
    /// Starts `equibridge ARGS`, logging to `log` (or inheriting stderr).
    pub fn start(name: &str, args: &[String], log: Option<&std::path::Path>) -> Proc {
        Proc::start_program(name, &bin().display().to_string(), args, log)
    }

    /// Starts any program (e.g. `ip netns exec NS equibridge …`), logging as [`Proc::start`].
    pub fn start_program(
        name: &str,
        program: &str,
        args: &[String],
        log: Option<&std::path::Path>,
    ) -> Proc {
        let mut cmd = Command::new(program);
        cmd.args(args).stdin(Stdio::null());
        match log {
            Some(p) => {
                let f = std::fs::File::create(p).expect("log file");
                cmd.stdout(f.try_clone().expect("log file")).stderr(f);
            }
            None => {
                cmd.stdout(Stdio::null());
            }
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc {
            child,
            name: name.to_string(),
            peak_mb: 0.0,
        }
    }

    /// Really kills the process (SIGKILL), as a crash would.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits for the process to exit within `timeout`; returns its success.
    pub fn wait(&mut self, timeout: Duration) -> Option<bool> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some(mb) = peak_rss_mb(self.child.id()) {
                self.peak_mb = self.peak_mb.max(mb);
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                return Some(st.success());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        None
    }
}

/// Waits until `f` holds, polling every 100 ms; panics naming `what` after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The peak resident memory of a running process, MB (`VmHWM` in `/proc/PID/status`).
pub fn peak_rss_mb(pid: u32) -> Option<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = text
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Zenoh flags for a node of a test network: one node listens on `port`, others connect.
pub fn zenoh_flags(prefix: &str, listen: Option<u16>, connect: &[u16]) -> Vec<String> {
    bridge::ZenohArgs::loopback(prefix, listen, connect).to_args()
}

/// Flags for a hub that routes for everyone (`-m router`), so every other node only needs a
/// link to it; peers would otherwise depend on gossip to link to each other directly.
pub fn router_flags(prefix: &str, port: u16) -> Vec<String> {
    let mut f = bridge::ZenohArgs::loopback(prefix, Some(port), &[]);
    f.mode = Some("router".into());
    f.to_args()
}

/// Waits until something listens on 127.0.0.1:`port` (clients give up at once otherwise).
pub fn wait_port(port: u16, timeout: Duration) {
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < timeout, "nothing listens on port {port}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Settings of a client of the hub of [`router_flags`], for a session opened in the test.
pub fn client_args(prefix: &str, port: u16) -> bridge::ZenohArgs {
    let mut f = bridge::ZenohArgs::loopback(prefix, None, &[port]);
    f.mode = Some("client".into());
    f
}

/// Flags for a client process of the hub of [`router_flags`].
pub fn client_flags(prefix: &str, port: u16) -> Vec<String> {
    client_args(prefix, port).to_args()
}

/// Runs `cmd`, which must succeed (its arguments and stderr in the failure), and returns its
/// stdout.
pub fn stdout_of_success(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{cmd:?}: {}\n{text}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// Runs `equibridge ARGS…`, which must succeed, and returns its stdout.
pub fn equibridge_ok<I, S>(args: I) -> String
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    stdout_of_success(Command::new(bin()).args(args))
}

/// Runs `equibridge dataset OP DIR`; returns whether it succeeded and its stdout.
pub fn dataset_cmd(op: &str, dir: &std::path::Path) -> (bool, String) {
    let out = Command::new(bin())
        .args(["dataset", op, &dir.display().to_string()])
        .output()
        .unwrap_or_else(|e| panic!("equibridge dataset {op}: {e}"));
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

/// Samples in a dataset directory, through the learner's own loader.
pub fn count_samples(dir: &std::path::Path) -> usize {
    let (ok, text) = dataset_cmd("info", dir);
    assert!(ok, "dataset info {} failed", dir.display());
    text.lines()
        .find_map(|l| l.strip_prefix("samples: "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no sample count in {text}"))
}

/// Starts `equibridge sim` serving `count` simulators of `family` with small images.
pub fn start_sims(
    family: &str,
    id: &str,
    count: usize,
    flags: &[String],
    log: Option<&std::path::Path>,
) -> Proc {
    start_sims_with(&bin(), family, id, count, flags, log)
}

/// [`start_sims`] with another binary that has the `sim` command (e.g. [`sim_host_bin`]).
pub fn start_sims_with(
    program: &std::path::Path,
    family: &str,
    id: &str,
    count: usize,
    flags: &[String],
    log: Option<&std::path::Path>,
) -> Proc {
    let mut args: Vec<String> = [
        "sim",
        "--family",
        family,
        "--id",
        id,
        "--count",
        &count.to_string(),
        "--width",
        "96",
        "--height",
        "32",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend_from_slice(flags);
    Proc::start_program(
        &format!("sim {id}"),
        &program.display().to_string(),
        &args,
        log,
    )
}
