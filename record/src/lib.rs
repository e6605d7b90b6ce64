//! Recordings of the bridge's traffic as MCAP files (`format`, `writer`, `reader`), the
//! recorder that subscribes to simulators on the bridge (`recorder`), robot logs (a folder of
//! camera images and an action CSV) turned into a recording (`import`), and a recording served
//! back as a simulator (`replay`), so that recorded data, live or from a robot, trains the
//! learner like a live simulator. Knows no torch and no simulator of its own.

pub mod draw;
pub mod format;
pub mod import;
pub mod live;
pub mod reader;
pub mod recorder;
pub mod replay;
pub mod writer;

pub use import::{import, ImportSpec, Imported};
pub use live::LiveView;
pub use reader::{RecordedEpisode, RecordedStep, Recording};
pub use recorder::{record, RecordSummary, RecorderConfig};
pub use replay::ReplaySim;
pub use writer::{McapSink, SinkStats};

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{0}: {1}")]
    Io(PathBuf, #[source] std::io::Error),
    #[error("writing {0}: {1}")]
    Write(PathBuf, String),
    /// A file that cannot be read as a recording, where.
    #[error("{path}: at byte {offset}: {what}")]
    Read {
        path: PathBuf,
        offset: u64,
        what: String,
    },
    #[error("JSON: {0}")]
    Json(String),
    #[error("a frame of simulator {0:?}, whose description is not recorded")]
    UnknownSim(String),
    #[error("{0}")]
    Shape(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("replay: {0}")]
    Replay(String),
    #[error("live view: {0}")]
    Live(String),
}

#[cfg(test)]
mod tests;
