//! The bridge every equibridge node links: key expressions, CBOR wire messages and their
//! validating codec, Zenoh session set-up from the command line, discovery through liveliness,
//! request/reply helpers and the live-parameter service. It knows nothing of torch or of any
//! simulator.

pub mod bench;
pub mod codec;
pub mod discovery;
pub mod error;
pub mod fuzz;
pub mod keys;
pub mod latency;
pub mod params;
pub mod pubsub;
pub mod query;
pub mod rejects;
pub mod session;
pub mod wire;

pub use error::BridgeError;
pub use keys::{KeySpace, NodeId, Role, SimKey};
pub use session::ZenohArgs;

/// Re-exported so dependents use the exact Zenoh the bridge was built with.
pub use zenoh;
