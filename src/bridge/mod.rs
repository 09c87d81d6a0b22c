//! Streaming joint plans to a robot's hardware bridge. The wire protocol is
//! `proto/kubm/bridge/v1/bridge.proto` (gRPC, one bidirectional stream per
//! session): the safety rules both ends apply, the streaming client, demonstrations
//! recorded and closed-loop evaluation through a bridge, and the reference bridge that wraps the simulator.

pub mod client;
pub mod eval;
pub mod record;
pub mod safety;
pub mod server;
pub mod session;
pub mod streaming;

/// The protocol's messages and gRPC client and server, generated from the
/// schema at build time.
#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod proto {
    tonic::include_proto!("kubm.bridge.v1");
}

/// The protocol version this build speaks.
pub const PROTOCOL_VERSION: u32 = 1;
