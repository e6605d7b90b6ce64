//! How the process's C allocator is set for training. libtorch allocates every activation and
//! gradient afresh each step through `malloc`; glibc serves the large ones with `mmap` and
//! hands them back with `munmap` on free (or trims its heaps), so each step pays a page fault
//! per 4 KiB it writes. Measured with `equibridge bench train` (PilotNet, 3 cameras, batch 64,
//! 2 threads): 6.4 M page faults and 10.7 s of system time in a 17 s run, 27.5 samples/s;
//! with glibc's mmap off, no trimming and one arena: 0.45 M faults, 1.0 s, 44.1 samples/s.
//! The cost is that memory freed by the learner stays with the process (its RSS is its peak).

/// Environment variable that leaves glibc's defaults alone when set to `default`.
pub const ENV: &str = "EQUIBRIDGE_MALLOC";

static APPLIED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Keeps freed memory in the process for reuse (glibc only; elsewhere a no-op). Call first
/// thing in `main`, before any thread starts. Returns whether the settings were applied.
pub fn keep_freed_memory() -> bool {
    let applied = !std::env::var(ENV).is_ok_and(|v| v == "default") && apply();
    APPLIED.store(applied, std::sync::atomic::Ordering::Relaxed);
    applied
}

/// Whether [`keep_freed_memory`] applied its settings in this process.
pub fn keeps_freed_memory() -> bool {
    APPLIED.load(std::sync::atomic::Ordering::Relaxed)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only changes allocator parameters; called before other threads exist.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
            && libc::mallopt(libc::M_ARENA_MAX, 1) == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}

/// Minor page faults and system CPU seconds of this process so far (Linux), for the
/// benchmarks to show what the allocator costs.
pub fn process_faults() -> Option<(i64, f64)> {
    // SAFETY: getrusage only writes into the struct we pass.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return None;
    }
    let sys = u.ru_stime.tv_sec as f64 + u.ru_stime.tv_usec as f64 * 1e-6;
    Some((u.ru_minflt, sys))
}

// Tested end to end (tests/bench.rs): the settings only hold when applied before any thread
// has its own arena, which a unit test's thread already has.
