//! Generates the gRPC code from `proto/gallop.proto` with protox (no system protoc).
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/gallop.proto");
    let fds = protox::compile(["proto/gallop.proto"], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    // Kept for gRPC reflection.
    std::fs::write(out.join("gallop_descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure()
        .build_server(std::env::var("CARGO_FEATURE_SERVER").is_ok())
        .build_client(std::env::var("CARGO_FEATURE_CLIENT").is_ok())
        // Tensor payloads as `Bytes`: decoded as slices of the receive buffer, not copies
        // (the broker holds one copy of each chunk in flight, not two).
        .bytes(".gallop.v1.Tensor.data")
        .type_attribute("gallop.v1.Manifest", "#[derive(serde::Serialize, serde::Deserialize)]")
        .type_attribute("gallop.v1.ObsField", "#[derive(serde::Serialize, serde::Deserialize)]")
        // Printed as JSON by `gallop policies` and `gallop stats`.
        .type_attribute("gallop.v1.PolicyInfo", "#[derive(serde::Serialize)]")
        .type_attribute("gallop.v1.BrokerStats", "#[derive(serde::Serialize)]")
        // Kept in the registry's index.json (and shown in List).
        .type_attribute(
            "gallop.v1.Promotion",
            "#[derive(serde::Serialize, serde::Deserialize)] #[serde(default)]",
        )
        .compile_fds(fds)?;
    Ok(())
}
