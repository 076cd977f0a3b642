//! Facts about a policy snapshot every process agrees on: where the manifest sits in the
//! ONNX file and how the digest is computed.
use sha2::{Digest, Sha256};

/// The ONNX `metadata_props` key holding the [`crate::pb::Manifest`] as JSON.
pub const MANIFEST_KEY: &str = "gallop.manifest";

/// Lower-case hex sha256 of `bytes` (the snapshot digest).
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}
