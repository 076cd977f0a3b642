//! The policy registry on disk: content-addressed snapshots, versions and tags.
//!
//! Layout under the registry folder: `blobs/<sha256>.onnx` (immutable) and `index.json`
//! (versions, their digests, manifests and the tag map). Every file is written to a temp
//! name, fsynced, renamed into place and the folder fsynced, so a crash leaves either the
//! old or the new file, never half of one. The registry survives restarts.
//!
//! Retention: a learner publishes every update (thousands of versions a run), so only the
//! newest `keep` versions and every tagged one stay; the index is saved first and the
//! unreferenced blobs deleted after, so a crash in between leaves an orphan blob (swept at
//! the next open), never an index entry without its blob.
use gallop_proto::pb::{Manifest, PolicyInfo, PolicySnapshot};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use gallop_proto::durable::write_atomic;
use gallop_proto::snapshot::sha256_hex;
use std::path::{Path, PathBuf};

/// Registry failures.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    /// Unknown version or tag.
    #[error("not found: {0}")]
    NotFound(String),
    /// The snapshot is not acceptable (digest, empty bytes).
    #[error("invalid snapshot: {0}")]
    Invalid(String),
    /// Disk trouble.
    #[error("registry i/o at {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Entry {
    version: u64,
    sha256: String,
    size_bytes: u64,
    iteration: u64,
    manifest: Option<Manifest>,
    /// The learner's signature (hex) and its key id; empty when unsigned (and in indexes
    /// written before signing existed).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    signature: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    key_id: String,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Index {
    versions: Vec<Entry>,
    tags: BTreeMap<String, u64>,
}

/// The registry. Not internally synchronised: the gRPC layer holds it behind a mutex.
pub struct Registry {
    dir: PathBuf,
    index: Index,
    /// Versions kept besides the tagged ones (0: all).
    keep: usize,
}

impl Registry {
    /// Opens (or creates) the registry at `dir`.
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, RegistryError> {
        let dir = dir.into();
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| RegistryError::Io { path, source }
        };
        std::fs::create_dir_all(dir.join("blobs")).map_err(io(&dir))?;
        let ip = dir.join("index.json");
        let index = match std::fs::read(&ip) {
            Ok(b) => serde_json::from_slice(&b).map_err(|e| RegistryError::Invalid(format!("{}: {e}", ip.display())))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Index::default(),
            Err(e) => return Err(io(&ip)(e)),
        };
        let reg = Self { dir, index, keep: 0 };
        reg.sweep();
        Ok(reg)
    }

    /// Keeps only the newest `n` versions and the tagged ones from now on (0: all).
    pub fn keep_versions(mut self, n: usize) -> Self {
        self.keep = n;
        self
    }

    /// Drops versions past the retention bound from the index (tagged ones stay); returns
    /// the digests of the blobs no remaining entry refers to.
    fn retain(&mut self) -> Vec<String> {
        if self.keep == 0 || self.index.versions.len() <= self.keep {
            return Vec::new();
        }
        let cut = self.index.versions[self.index.versions.len() - self.keep].version;
        let tagged: std::collections::BTreeSet<u64> = self.index.tags.values().copied().collect();
        let (kept, dropped): (Vec<Entry>, Vec<Entry>) = std::mem::take(&mut self.index.versions).into_iter().partition(|e| e.version >= cut || tagged.contains(&e.version));
        self.index.versions = kept;
        let mut orphaned: Vec<String> = dropped.into_iter().map(|e| e.sha256).filter(|sha| !self.index.versions.iter().any(|e| &e.sha256 == sha)).collect();
        orphaned.sort();
        orphaned.dedup();
        orphaned
    }

    /// Deletes one blob; a failure is logged (a stray blob costs disk, not correctness,
    /// and the next open sweeps it).
    fn remove_blob(&self, sha: &str) {
        let path = self.blob_path(sha);
        if let Err(e) = std::fs::remove_file(&path) {
            tracing::warn!("registry: cannot remove {}: {e}", path.display());
        }
    }

    /// At open: deletes the blobs no index entry refers to (a crash between saving the index
    /// and deleting a dropped version's blob) and the temp files of writes a crash cut short
    /// (`.index.json.tmp-*` beside the index, `.*.tmp-*` among the blobs).
    fn sweep(&self) {
        if let Ok(dir) = std::fs::read_dir(&self.dir) {
            for f in dir.flatten() {
                let name = f.file_name().to_string_lossy().into_owned();
                if name.starts_with('.') && name.contains(".tmp-") && f.path().is_file() {
                    let _ = std::fs::remove_file(f.path());
                }
            }
        }
        let live: std::collections::BTreeSet<String> = self.index.versions.iter().map(|e| format!("{}.onnx", e.sha256)).collect();
        let Ok(dir) = std::fs::read_dir(self.dir.join("blobs")) else { return };
        for f in dir.flatten() {
            let name = f.file_name().to_string_lossy().into_owned();
            if !live.contains(&name)
                && let Err(e) = std::fs::remove_file(f.path())
            {
                tracing::warn!("registry: cannot remove {}: {e}", f.path().display());
            }
        }
    }

    fn save_index(&self) -> Result<(), RegistryError> {
        let p = self.dir.join("index.json");
        let bytes = serde_json::to_vec_pretty(&self.index).expect("index serialises");
        write_atomic(&p, &bytes).map_err(|source| RegistryError::Io { path: p, source })
    }

    fn blob_path(&self, sha: &str) -> PathBuf {
        self.dir.join("blobs").join(format!("{sha}.onnx"))
    }

    /// The newest version (0 when empty).
    pub fn latest_version(&self) -> u64 {
        self.index.versions.last().map(|e| e.version).unwrap_or(0)
    }

    /// Stores a snapshot as the next version and tags it `latest`. The digest is checked.
    pub fn publish(&mut self, snap: &PolicySnapshot) -> Result<PolicyInfo, RegistryError> {
        if snap.onnx.is_empty() {
            return Err(RegistryError::Invalid("empty onnx".into()));
        }
        let sha = sha256_hex(&snap.onnx);
        if !snap.sha256.is_empty() && snap.sha256 != sha {
            return Err(RegistryError::Invalid(format!("sha256 {} does not match the bytes ({sha})", snap.sha256)));
        }
        // A publisher retrying a call whose reply it lost sends the same bytes for the same
        // iteration again: that is the version it already has, not a new one.
        if let Some(last) = self.index.versions.last()
            && last.sha256 == sha
            && last.iteration == snap.iteration
            && last.signature == hex::encode(&snap.signature)
            && snap.tags.iter().all(|t| self.index.tags.get(t) == Some(&last.version))
        {
            return Ok(self.info(last.version).expect("exists"));
        }
        let path = self.blob_path(&sha);
        if !path.exists() {
            write_atomic(&path, &snap.onnx).map_err(|source| RegistryError::Io { path: path.clone(), source })?;
        }
        let version = self.latest_version().max(snap.version.saturating_sub(1)) + 1;
        self.index.versions.push(Entry {
            version,
            sha256: sha,
            size_bytes: snap.onnx.len() as u64,
            iteration: snap.iteration,
            manifest: snap.manifest.clone(),
            signature: hex::encode(&snap.signature),
            key_id: snap.key_id.clone(),
        });
        self.index.tags.insert("latest".into(), version);
        for t in &snap.tags {
            self.index.tags.insert(t.clone(), version);
        }
        let orphaned = self.retain();
        self.save_index()?;
        for sha in &orphaned {
            self.remove_blob(sha);
        }
        Ok(self.info(version).expect("just added"))
    }

    /// Points `tag` at `version`.
    pub fn set_tag(&mut self, tag: &str, version: u64) -> Result<PolicyInfo, RegistryError> {
        if tag.is_empty() {
            return Err(RegistryError::Invalid("empty tag".into()));
        }
        if !self.index.versions.iter().any(|e| e.version == version) {
            return Err(RegistryError::NotFound(format!("version {version}")));
        }
        self.index.tags.insert(tag.into(), version);
        self.save_index()?;
        Ok(self.info(version).expect("exists"))
    }

    /// The version a tag points at.
    pub fn resolve(&self, tag: &str) -> Option<u64> {
        self.index.tags.get(if tag.is_empty() { "latest" } else { tag }).copied()
    }

    fn entry(&self, version: u64) -> Option<&Entry> {
        self.index.versions.iter().find(|e| e.version == version)
    }

    fn tags_of(&self, version: u64) -> Vec<String> {
        self.index.tags.iter().filter(|(_, v)| **v == version).map(|(t, _)| t.clone()).collect()
    }

    /// Metadata of one version.
    pub fn info(&self, version: u64) -> Option<PolicyInfo> {
        self.entry(version).map(|e| PolicyInfo {
            version,
            sha256: e.sha256.clone(),
            size_bytes: e.size_bytes,
            iteration: e.iteration,
            tags: self.tags_of(version),
            key_id: e.key_id.clone(),
        })
    }

    /// Every version, oldest first.
    pub fn list(&self) -> Vec<PolicyInfo> {
        self.index.versions.iter().filter_map(|e| self.info(e.version)).collect()
    }

    /// The full snapshot of one version (bytes read from disk and re-verified).
    pub fn get(&self, version: u64) -> Result<PolicySnapshot, RegistryError> {
        let e = self.entry(version).ok_or_else(|| RegistryError::NotFound(format!("version {version}")))?;
        let path = self.blob_path(&e.sha256);
        let onnx = std::fs::read(&path).map_err(|source| RegistryError::Io { path: path.clone(), source })?;
        if sha256_hex(&onnx) != e.sha256 {
            return Err(RegistryError::Invalid(format!("{} is corrupt", path.display())));
        }
        let signature = hex::decode(&e.signature).map_err(|_| RegistryError::Invalid(format!("version {version}: the stored signature is not hex")))?;
        Ok(PolicySnapshot {
            version,
            sha256: e.sha256.clone(),
            onnx,
            manifest: e.manifest.clone(),
            iteration: e.iteration,
            tags: self.tags_of(version),
            signature,
            key_id: e.key_id.clone(),
        })
    }
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn publish_tag_and_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Registry::open(dir.path()).unwrap();
        let snap = PolicySnapshot { onnx: b"model-a".to_vec(), iteration: 3, ..Default::default() };
        let a = r.publish(&snap).unwrap();
        assert_eq!(a.version, 1);
        let b = r.publish(&PolicySnapshot { onnx: b"model-b".to_vec(), ..Default::default() }).unwrap();
        assert_eq!(b.version, 2);
        // A retried publish (same bytes, same iteration) is the same version...
        assert_eq!(r.publish(&PolicySnapshot { onnx: b"model-b".to_vec(), ..Default::default() }).unwrap().version, 2);
        // ...the same bytes at another iteration are not (a resumed learner republishing).
        assert_eq!(r.publish(&PolicySnapshot { onnx: b"model-b".to_vec(), iteration: 7, ..Default::default() }).unwrap().version, 3);
        r.set_tag("promoted", 1).unwrap();
        assert!(matches!(r.set_tag("promoted", 9), Err(RegistryError::NotFound(_))));
        let bad = PolicySnapshot { onnx: b"x".to_vec(), sha256: "00".into(), ..Default::default() };
        assert!(matches!(r.publish(&bad), Err(RegistryError::Invalid(_))));
        drop(r);
        let r = Registry::open(dir.path()).unwrap();
        assert_eq!(r.resolve("latest"), Some(3));
        assert_eq!(r.resolve("promoted"), Some(1));
        assert_eq!(r.get(1).unwrap().onnx, b"model-a");
        assert_eq!(r.get(1).unwrap().iteration, 3);
        // Retention: the newest 2 and the tagged version 1 stay, with their blobs only.
        let mut r = r.keep_versions(2);
        for k in 0..4u8 {
            r.publish(&PolicySnapshot { onnx: vec![b'c', k], iteration: 10 + k as u64, ..Default::default() }).unwrap();
        }
        assert_eq!(r.list().iter().map(|p| p.version).collect::<Vec<_>>(), vec![1, 6, 7]);
        assert_eq!(r.get(1).unwrap().onnx, b"model-a");
        assert!(matches!(r.get(5), Err(RegistryError::NotFound(_))));
        assert_eq!(std::fs::read_dir(dir.path().join("blobs")).unwrap().count(), 3);
        // A blob no entry names (a crash between index and sweep) and the temp files of
        // writes a crash cut short go at the next open.
        std::fs::write(dir.path().join("blobs/orphan.onnx"), b"x").unwrap();
        std::fs::write(dir.path().join("blobs/.abc.onnx.tmp-7"), b"x").unwrap();
        std::fs::write(dir.path().join(".index.json.tmp-7"), b"{").unwrap();
        drop(r);
        let r = Registry::open(dir.path()).unwrap();
        assert_eq!(std::fs::read_dir(dir.path().join("blobs")).unwrap().count(), 3);
        assert_eq!(r.resolve("latest"), Some(7));
        // No temp files remain.
        let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".tmp")).collect();
        assert!(leftovers.is_empty());
    }
}
