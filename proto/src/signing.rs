//! Snapshot signatures: the learner signs, actors and deploy agents verify.
//!
//! A signature is ed25519 (ring) over [`message`]: a domain tag, the sha256 of the ONNX bytes
//! (computed by the verifier, never taken from the wire), the learner iteration and the
//! manifest's protobuf encoding. The ONNX bytes carry the manifest too, so a valid signature
//! binds the weights, the robot contract and the iteration the learner made them at.
//!
//! Key files are one line of hex each (`gallop keygen`): `NAME.key` is the 32-byte seed,
//! `NAME.pub` the 32-byte public key. A key's id is the first 16 hex digits of the sha256 of
//! its public key; the broker stores it with the signature and shows it in List.
use crate::pb::PolicySnapshot;
use crate::security::{SecurityError, read_text};
use prost::Message;
use ring::signature::{ED25519, Ed25519KeyPair, KeyPair, UnparsedPublicKey};

const DOMAIN: &[u8] = b"gallop.snapshot.v1\n";

/// The bytes a snapshot's signature covers.
pub fn message(snap: &PolicySnapshot) -> Vec<u8> {
    let mut m = DOMAIN.to_vec();
    m.extend_from_slice(crate::snapshot::sha256_hex(&snap.onnx).as_bytes());
    m.push(b'\n');
    m.extend_from_slice(&snap.iteration.to_le_bytes());
    if let Some(manifest) = &snap.manifest {
        m.extend_from_slice(&manifest.encode_to_vec());
    }
    m
}

/// A public key's id (16 hex digits).
pub fn key_id(public: &[u8]) -> String {
    crate::snapshot::sha256_hex(public)[..16].to_string()
}

/// 32 bytes from the operating system's CSPRNG.
pub fn random_32() -> [u8; 32] {
    let mut b = [0u8; 32];
    ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut b)
        .expect("the OS random source works");
    b
}

fn hex_32(text: &str, path: &str) -> Result<[u8; 32], SecurityError> {
    let bad = |reason: &str| SecurityError::File { path: path.into(), reason: reason.into() };
    let bytes =
        hex::decode(text.trim()).map_err(|_| bad("expected one line of hex (gallop keygen)"))?;
    bytes.try_into().map_err(|_| bad("expected 32 bytes (64 hex digits)"))
}

/// The learner's signing key.
pub struct SigningKey {
    pair: Ed25519KeyPair,
    id: String,
}

impl SigningKey {
    /// A fresh key pair: (seed hex, public key hex), the contents of `NAME.key` and `NAME.pub`.
    pub fn generate() -> (String, String) {
        let seed = random_32();
        let key = Self::from_seed(&seed).expect("any 32 bytes are an ed25519 seed");
        (hex::encode(seed), key.public_hex())
    }

    fn from_seed(seed: &[u8; 32]) -> Result<Self, ring::error::KeyRejected> {
        let pair = Ed25519KeyPair::from_seed_unchecked(seed)?;
        let id = key_id(pair.public_key().as_ref());
        Ok(Self { pair, id })
    }

    /// Parses a `.key` file's text; `origin` names it in errors.
    pub fn from_hex(text: &str, origin: &str) -> Result<Self, SecurityError> {
        let seed = hex_32(text, origin)?;
        Self::from_seed(&seed)
            .map_err(|e| SecurityError::File { path: origin.into(), reason: e.to_string() })
    }

    /// The public key as hex (a `.pub` file's text).
    pub fn public_hex(&self) -> String {
        hex::encode(self.pair.public_key().as_ref())
    }

    /// The key's id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Sets `snap.signature` and `snap.key_id`.
    pub fn sign(&self, snap: &mut PolicySnapshot) {
        snap.signature = self.pair.sign(&message(snap)).as_ref().to_vec();
        snap.key_id = self.id.clone();
    }
}

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SigningKey").field("id", &self.id).finish_non_exhaustive()
    }
}

/// Why a snapshot's signature is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SignatureError {
    /// It has none, and keys are pinned.
    #[error("snapshot v{version} is unsigned; trusted keys are {trusted:?}")]
    Unsigned {
        /// The snapshot.
        version: u64,
        /// Ids of the trusted keys.
        trusted: Vec<String>,
    },
    /// It names a key that is not trusted.
    #[error(
        "snapshot v{version} is signed by key {key_id:?}, which is not trusted (trusted: {trusted:?})"
    )]
    UnknownKey {
        /// The snapshot.
        version: u64,
        /// The key it names.
        key_id: String,
        /// Ids of the trusted keys.
        trusted: Vec<String>,
    },
    /// The signature does not match the bytes (tampered, or signed by another key).
    #[error(
        "snapshot v{version}: the signature by key {key_id} does not verify (tampered bytes, manifest or iteration)"
    )]
    Invalid {
        /// The snapshot.
        version: u64,
        /// The key it names.
        key_id: String,
    },
}

/// The public keys a process trusts. With none, every snapshot is accepted (signatures are
/// off); with any, only snapshots signed by one of them.
#[derive(Debug, Clone, Default)]
pub struct Trust {
    keys: Vec<(String, Vec<u8>)>,
}

impl Trust {
    /// Loads `.pub` files (`[security.signing] trusted`).
    pub fn load(files: &[String]) -> Result<Self, SecurityError> {
        let mut keys = Vec::new();
        for f in files {
            let text = read_text(f)?;
            let public = hex_32(&text, f)?;
            keys.push((key_id(&public), public.to_vec()));
        }
        Ok(Self { keys })
    }

    /// Trusts exactly these public keys (hex), e.g. a signer's own.
    pub fn from_public_hex(keys: &[&str]) -> Result<Self, SecurityError> {
        let keys = keys
            .iter()
            .map(|k| hex_32(k, "public key").map(|p| (key_id(&p), p.to_vec())))
            .collect::<Result<_, _>>()?;
        Ok(Self { keys })
    }

    /// Whether any key is pinned.
    pub fn enabled(&self) -> bool {
        !self.keys.is_empty()
    }

    /// The ids of the trusted keys.
    pub fn ids(&self) -> Vec<String> {
        self.keys.iter().map(|(id, _)| id.clone()).collect()
    }

    /// Accepts `snap` if no key is pinned or it is signed by a pinned one.
    pub fn verify(&self, snap: &PolicySnapshot) -> Result<(), SignatureError> {
        if !self.enabled() {
            return Ok(());
        }
        if snap.signature.is_empty() {
            return Err(SignatureError::Unsigned { version: snap.version, trusted: self.ids() });
        }
        let Some((_, public)) = self.keys.iter().find(|(id, _)| *id == snap.key_id) else {
            return Err(SignatureError::UnknownKey {
                version: snap.version,
                key_id: snap.key_id.clone(),
                trusted: self.ids(),
            });
        };
        UnparsedPublicKey::new(&ED25519, public).verify(&message(snap), &snap.signature).map_err(
            |_| SignatureError::Invalid { version: snap.version, key_id: snap.key_id.clone() },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pb::Manifest;

    fn snap() -> PolicySnapshot {
        PolicySnapshot {
            version: 7,
            onnx: b"weights".to_vec(),
            iteration: 40,
            manifest: Some(Manifest {
                robot: "lite3".into(),
                history_len: 10,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn signed_snapshots_verify_and_any_change_is_refused() {
        let (seed, public) = SigningKey::generate();
        let key = SigningKey::from_hex(&seed, "test.key").unwrap();
        assert_eq!(key.public_hex(), public);
        let trust = Trust::from_public_hex(&[&public]).unwrap();
        let mut s = snap();
        assert!(matches!(trust.verify(&s), Err(SignatureError::Unsigned { .. })));
        assert!(Trust::default().verify(&s).is_ok(), "no pinned key: signatures are off");
        key.sign(&mut s);
        assert_eq!(s.key_id, key.id());
        trust.verify(&s).unwrap();
        // The version is the registry's, not signed: re-versioning keeps it valid.
        trust.verify(&PolicySnapshot { version: 99, ..s.clone() }).unwrap();
        let tampered = [
            PolicySnapshot { onnx: b"weightz".to_vec(), ..s.clone() },
            PolicySnapshot { iteration: 41, ..s.clone() },
            PolicySnapshot {
                manifest: Some(Manifest { robot: "other".into(), ..s.manifest.clone().unwrap() }),
                ..s.clone()
            },
        ];
        for t in tampered {
            assert!(matches!(trust.verify(&t), Err(SignatureError::Invalid { .. })), "{t:?}");
        }
        // Another key's signature under this key's id does not verify; under its own id the
        // key is unknown.
        let other = SigningKey::from_hex(&SigningKey::generate().0, "other.key").unwrap();
        let mut forged = snap();
        other.sign(&mut forged);
        assert!(matches!(trust.verify(&forged), Err(SignatureError::UnknownKey { .. })));
        forged.key_id = key.id().to_string();
        assert!(matches!(trust.verify(&forged), Err(SignatureError::Invalid { .. })));
        // Rotation: trusting both accepts both.
        let both = Trust::from_public_hex(&[&public, &other.public_hex()]).unwrap();
        let mut by_other = snap();
        other.sign(&mut by_other);
        both.verify(&by_other).unwrap();
        both.verify(&s).unwrap();
    }

    #[test]
    fn key_files_are_checked() {
        assert!(SigningKey::from_hex("zz", "a.key").unwrap_err().to_string().contains("a.key"));
        assert!(
            SigningKey::from_hex("abcd", "a.key").unwrap_err().to_string().contains("32 bytes")
        );
        assert!(
            Trust::load(&["/nonexistent/k.pub".into()])
                .unwrap_err()
                .to_string()
                .contains("/nonexistent/k.pub")
        );
    }
}
