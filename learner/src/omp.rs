//! How long libtorch's OpenMP workers spin between operations. libgomp keeps each idle worker
//! busy-waiting for `GOMP_SPINCOUNT` iterations (300,000 by default) after every parallel
//! region before it sleeps; in a closed loop the simulators render on the same two cores, and
//! a worker spinning between two small inference operations takes the core a renderer needs.
//! Measured with `equibridge bench loop` (PilotNet at 66×200, 2 torch threads, 2026-12-23,
//! alternated twice): 16 simulators 567, 607 steps/s with the default against 733, 718 with
//! `GOMP_SPINCOUNT=10000`; one simulator's p50 2.21, 2.08 ms against 1.78, 1.87. Training
//! wants the spinning: the quick preset's representations took 33 / 45 s with the default and
//! 39 / 59 s with 10,000, so only the commands that answer a closed loop and train nothing
//! (`drive`, `bench loop`) ask for it. libgomp reads the variable once, when libtorch is loaded
//! and before `main`, so the binary sets it by re-executing itself.

use std::ffi::OsString;

/// Environment variable that leaves libgomp's defaults alone when set to `default`.
pub const ENV: &str = "EQUIBRIDGE_GOMP";

/// The spin count set when the user set none.
pub const SPINCOUNT: &str = "10000";

/// What [`limit_spinning`] would do in an environment read through `var`: `Some(value)` to
/// re-execute with `GOMP_SPINCOUNT=value`, `None` to leave the process as it is (the user set
/// the spin count or the wait policy, or opted out with `EQUIBRIDGE_GOMP=default`).
pub fn spincount_to_set(var: impl Fn(&str) -> Option<OsString>) -> Option<&'static str> {
    let opted_out = var(ENV).is_some_and(|v| v == "default");
    let user_set = var("GOMP_SPINCOUNT").is_some() || var("OMP_WAIT_POLICY").is_some();
    (!opted_out && !user_set).then_some(SPINCOUNT)
}

/// Re-executes the process with `GOMP_SPINCOUNT` set (same executable, arguments and
/// environment otherwise) unless [`spincount_to_set`] says not to. Call first thing in `main`,
/// before any thread starts. Returns only when it did not re-execute, or when `exec` failed
/// (the process then goes on with libgomp's defaults).
#[cfg(unix)]
pub fn limit_spinning() {
    use std::os::unix::process::CommandExt;
    let Some(value) = spincount_to_set(|k| std::env::var_os(k)) else {
        return;
    };
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let mut args = std::env::args_os();
    let mut cmd = std::process::Command::new(exe);
    if let Some(arg0) = args.next() {
        cmd.arg0(arg0);
    }
    // `exec` only returns on failure; then the defaults stay, which is only slower.
    let _failed = cmd.args(args).env("GOMP_SPINCOUNT", value).exec();
}

#[cfg(not(unix))]
pub fn limit_spinning() {}

/// The spin count this process's libgomp was started with, for the benchmarks' headers.
pub fn spincount() -> String {
    std::env::var("GOMP_SPINCOUNT").unwrap_or_else(|_| "libgomp default".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_the_spin_count_only_where_the_user_set_nothing() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| OsString::from(v))
            }
        };
        assert_eq!(spincount_to_set(env(&[])), Some(SPINCOUNT));
        assert_eq!(spincount_to_set(env(&[("GOMP_SPINCOUNT", "300000")])), None);
        assert_eq!(
            spincount_to_set(env(&[("OMP_WAIT_POLICY", "passive")])),
            None
        );
        assert_eq!(spincount_to_set(env(&[(ENV, "default")])), None);
        assert_eq!(spincount_to_set(env(&[(ENV, "other")])), Some(SPINCOUNT));
    }
}
