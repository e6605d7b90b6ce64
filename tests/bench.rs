//! The benchmark commands end to end: `bench loop` drives real simulators over a real Zenoh
//! session and reports every row; `bench train` shows the allocator settings of
//! `learner::alloc` at work (page faults with and without them); the closed-loop commands set
//! libgomp's spin count for themselves (`learner::omp`).
#![allow(clippy::unwrap_used, clippy::too_many_lines)] // tests: a panic is how they fail, a scenario reads top to bottom

use equibridge_e2e::{bin, prefix, stdout_of_success};
use std::process::Command;

fn run(args: &[&str], env: &[(&str, &str)]) -> String {
    stdout_of_success(
        Command::new(bin())
            .args(args)
            // What `learner::omp` reads comes from the test alone.
            .env_remove("GOMP_SPINCOUNT")
            .env_remove("OMP_WAIT_POLICY")
            .env_remove("EQUIBRIDGE_GOMP")
            .envs(env.iter().copied()),
    )
}

/// Table rows of `| a | b | … |` lines that start with a number.
fn rows(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .filter(|l| l.starts_with("| ") && l[2..].starts_with(|c: char| c.is_ascii_digit()))
        .map(|l| {
            l.trim_matches('|')
                .split('|')
                .map(|c| c.trim().to_string())
                .collect()
        })
        .collect()
}

#[test]
fn bench_loop_runs_every_simulator_count() {
    let p = prefix("bench-loop");
    let out = run(
        &[
            "bench",
            "loop",
            "--sims",
            "1,3",
            "--variant",
            "quick",
            "--episodes",
            "2",
            "--steps",
            "25",
            "--device",
            "cpu",
            "--no-multicast-scouting",
            "--prefix",
            &p,
        ],
        &[],
    );
    // The machine the figures came from heads them (`cli::machine`).
    assert!(
        out.lines()
            .any(|l| l.starts_with("machine: ") && l.contains(" logical cores")),
        "{out}"
    );
    let rows = rows(&out);
    assert_eq!(rows.len(), 2, "{out}");
    for (row, sims) in rows.iter().zip([1u64, 3]) {
        assert_eq!(row[0].parse::<u64>().unwrap(), sims, "{out}");
        // Every episode runs its 25 steps (the routes are far longer).
        assert_eq!(row[1].parse::<u64>().unwrap(), sims * 2 * 25, "{out}");
        let p50: f64 = row[4].parse().unwrap_or_else(|_| panic!("p50 in {out}"));
        let p99: f64 = row[5].parse().unwrap_or_else(|_| panic!("p99 in {out}"));
        assert!(p50 > 0.0 && p99 >= p50, "{out}");
    }
}

/// The closed-loop commands re-execute themselves with libgomp's spin count shortened unless
/// the user set it or opted out (`learner::omp`); the header says what the process ran with.
#[test]
fn bench_loop_runs_with_the_spin_count_it_set_or_was_given() {
    let p = prefix("bench-spin");
    let header = |env: &[(&str, &str)]| -> String {
        let args = [
            "bench",
            "loop",
            "--sims",
            "1",
            "--variant",
            "quick",
            "--episodes",
            "1",
            "--steps",
            "5",
            "--device",
            "cpu",
            "--no-multicast-scouting",
            "--prefix",
            &p,
        ];
        let out = run(&args, env);
        let line = out
            .lines()
            .find(|l| l.starts_with("closed loop: "))
            .unwrap_or_else(|| panic!("no header in {out}"))
            .to_string();
        assert_eq!(rows(&out).len(), 1, "{out}");
        line
    };
    let set = header(&[]);
    assert!(set.contains("GOMP_SPINCOUNT 10000)"), "{set}");
    let given = header(&[("GOMP_SPINCOUNT", "500")]);
    assert!(given.contains("GOMP_SPINCOUNT 500)"), "{given}");
    let opted_out = header(&[("EQUIBRIDGE_GOMP", "default")]);
    assert!(
        opted_out.contains("GOMP_SPINCOUNT libgomp default)"),
        "{opted_out}"
    );
}

#[test]
fn training_keeps_freed_memory_instead_of_faulting_it_in_again() {
    let faults = |env: &[(&str, &str)]| -> (i64, String) {
        let out = run(
            &[
                "bench",
                "train",
                "--device",
                "cpu",
                "--variants",
                "pilotnet",
                "--repr-steps",
                "3",
                "--threads",
                "2",
            ],
            env,
        );
        let line = out
            .lines()
            .find(|l| l.starts_with("process: "))
            .unwrap_or_else(|| panic!("no process line in {out}"))
            .to_string();
        let n = line["process: ".len()..]
            .split_whitespace()
            .next()
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{line}"));
        (n, line)
    };
    let (kept, kept_line) = faults(&[]);
    let (default, default_line) = faults(&[("EQUIBRIDGE_MALLOC", "default")]);
    assert!(kept_line.contains("freed memory kept"), "{kept_line}");
    // Training keeps libgomp's spinning (`learner::omp`: it trains faster with it).
    assert!(
        kept_line.ends_with("GOMP_SPINCOUNT libgomp default"),
        "{kept_line}"
    );
    assert!(default_line.contains("glibc defaults"), "{default_line}");
    // Measured: about 0.45 M against 6.4 M for the full benchmark.
    assert!(
        kept * 3 < default,
        "kept: {kept_line}\ndefault: {default_line}"
    );
}
