//! Streaming joint plans to a robot's hardware bridge. The wire protocol is
//! `proto/kubm/bridge/v1/bridge.proto` (gRPC, one bidirectional stream per
//! session); this module holds the pieces both ends share, starting with the
//! safety rules every plan passes before it is sent and again at the bridge.

pub mod safety;
