//! What every binary does around its command: logging, the runtime, one error message.

use std::future::Future;
use std::time::Duration;

/// Logs to stderr, `RUST_LOG` filtering (default: info, Zenoh's own at warn).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    // Colour only on a terminal: logs redirected to a file or a pipe stay plain text.
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

/// Runs `command` on a multi-threaded runtime. Errors end the process with one message (the
/// chain of causes on one line) and exit code 1, never with a stack trace, whatever
/// `RUST_BACKTRACE` says.
pub fn main_with<F>(command: F) -> std::process::ExitCode
where
    F: Future<Output = anyhow::Result<()>>,
{
    init_tracing();
    let out = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(anyhow::Error::from)
        .and_then(|rt| {
            let out = rt.block_on(command);
            // An embedded simulator stuck inside a step (rendering, in `block_in_place`)
            // would keep the runtime's drop waiting for it forever, and a command that has
            // already failed with a clear error would never exit. Give blocking work a
            // moment, then leave it behind.
            rt.shutdown_timeout(Duration::from_secs(5));
            out
        });
    match out {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
