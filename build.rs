//! Generates the bridge protocol's Rust types and gRPC client and server from
//! `proto/kubm/bridge/v1/bridge.proto` (pure Rust: `protox` parses the schema,
//! so no `protoc` is needed). Only with the `bridge` feature.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    #[cfg(feature = "bridge")]
    {
        println!("cargo:rerun-if-changed=proto");
        let fds = protox::compile(["kubm/bridge/v1/bridge.proto"], ["proto"])?;
        tonic_prost_build::configure().compile_fds(fds)?;
    }
    Ok(())
}
