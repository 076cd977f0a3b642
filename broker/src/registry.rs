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
//!
//! Promotion: the `promoted` tag (what deploy agents follow) moves only through
//! [`Registry::promote`], which checks that the evaluation it carries beats the version
//! promoted now, measured in the same evaluation, and keeps a record of every move (who,
//! what, the scores, why) in the index.
use gallop_proto::durable::write_atomic;
use gallop_proto::pb::{Manifest, PolicyInfo, PolicySnapshot, Promotion};
use gallop_proto::snapshot::sha256_hex;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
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
    /// A promotion the gate refuses (it does not beat the promoted version, `promoted`
    /// moved since its evaluation), or `promoted` moved by SetTag.
    #[error("promotion refused: {0}")]
    Refused(String),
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
    /// The curriculum the snapshot hands to starting actors (per terrain type, robot-steps
    /// per level); empty for runs without terrain and in older indexes.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    curriculum: BTreeMap<String, Vec<u64>>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Index {
    versions: Vec<Entry>,
    tags: BTreeMap<String, u64>,
    /// Every move of `promoted`, oldest first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    promotions: Vec<Promotion>,
}

/// What an index read from disk must hold before anything acts on it: versions positive
/// and strictly increasing (a version names one entry), digests of 64 lower-case hex digits
/// (a digest becomes a file name: nothing else may reach the file system), and tags naming
/// listed versions.
fn check_index(index: &Index) -> Result<(), String> {
    let mut last = 0;
    for e in &index.versions {
        if e.version <= last {
            return Err(format!("version {} after {last}: versions must increase", e.version));
        }
        last = e.version;
        if e.sha256.len() != 64
            || !e.sha256.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
        {
            return Err(format!(
                "version {}: sha256 {:?} is not 64 lower-case hex digits",
                e.version, e.sha256
            ));
        }
    }
    for (tag, v) in &index.tags {
        if index.versions.binary_search_by_key(v, |e| e.version).is_err() {
            return Err(format!("tag {tag:?} names version {v}, which is not listed"));
        }
    }
    Ok(())
}

/// The tag deploy agents follow; it moves only through [`Registry::promote`].
pub const PROMOTED: &str = "promoted";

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
            Ok(b) => serde_json::from_slice(&b)
                .map_err(|e| RegistryError::Invalid(format!("{}: {e}", ip.display())))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Index::default(),
            Err(e) => return Err(io(&ip)(e)),
        };
        check_index(&index)
            .map_err(|e| RegistryError::Invalid(format!("{}: {e}", ip.display())))?;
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
        let (kept, dropped): (Vec<Entry>, Vec<Entry>) = std::mem::take(&mut self.index.versions)
            .into_iter()
            .partition(|e| e.version >= cut || tagged.contains(&e.version));
        self.index.versions = kept;
        let mut orphaned: Vec<String> = dropped
            .into_iter()
            .map(|e| e.sha256)
            .filter(|sha| !self.index.versions.iter().any(|e| &e.sha256 == sha))
            .collect();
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
        gallop_proto::durable::sweep_temps(&self.dir);
        let live: std::collections::BTreeSet<String> =
            self.index.versions.iter().map(|e| format!("{}.onnx", e.sha256)).collect();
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
            return Err(RegistryError::Invalid(format!(
                "sha256 {} does not match the bytes ({sha})",
                snap.sha256
            )));
        }
        if snap.tags.iter().any(|t| t == PROMOTED) {
            return Err(RegistryError::Refused(format!(
                "a snapshot cannot be published as `{PROMOTED}`: it moves only after an evaluation (Promote)"
            )));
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
            write_atomic(&path, &snap.onnx)
                .map_err(|source| RegistryError::Io { path: path.clone(), source })?;
        }
        let version = self
            .latest_version()
            .max(snap.version.saturating_sub(1))
            .checked_add(1)
            .ok_or_else(|| RegistryError::Invalid("version numbers are exhausted".into()))?;
        self.index.versions.push(Entry {
            version,
            sha256: sha,
            size_bytes: snap.onnx.len() as u64,
            iteration: snap.iteration,
            manifest: snap.manifest.clone(),
            signature: hex::encode(&snap.signature),
            key_id: snap.key_id.clone(),
            curriculum: gallop_proto::curriculum::from_wire(&snap.curriculum),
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

    /// Points `tag` at `version` (any tag but `latest`, which follows publishing, and
    /// `promoted`, which only [`Registry::promote`] moves).
    pub fn set_tag(&mut self, tag: &str, version: u64) -> Result<PolicyInfo, RegistryError> {
        if tag.is_empty() {
            return Err(RegistryError::Invalid("empty tag".into()));
        }
        if tag == PROMOTED {
            return Err(RegistryError::Refused(format!(
                "`{PROMOTED}` moves only after an evaluation (Promote: `gallop promote --version {version}`)"
            )));
        }
        if tag == "latest" {
            return Err(RegistryError::Invalid(
                "`latest` names the newest published version; it cannot be set".into(),
            ));
        }
        if !self.index.versions.iter().any(|e| e.version == version) {
            return Err(RegistryError::NotFound(format!("version {version}")));
        }
        self.index.tags.insert(tag.into(), version);
        self.save_index()?;
        Ok(self.info(version).expect("exists"))
    }

    /// Moves `promoted` to `record.version` if the gate passes: the version exists,
    /// `promoted` still names `record.previous` (0: nothing yet), and either the record is
    /// forced (with a reason) or its score is a finite number above `previous_score` on a
    /// named metric. The record (stamped by the caller with who and when) is kept.
    pub fn promote(&mut self, record: Promotion) -> Result<PolicyInfo, RegistryError> {
        let v = record.version;
        if self.entry(v).is_none() {
            return Err(RegistryError::NotFound(format!("version {v}")));
        }
        let current = self.resolve(PROMOTED).unwrap_or(0);
        if record.previous != current {
            return Err(RegistryError::Refused(format!(
                "version {v} was evaluated against promoted version {}, but {PROMOTED} names {current} now: evaluate again",
                record.previous
            )));
        }
        if v == current {
            return Err(RegistryError::Refused(format!("version {v} is already {PROMOTED}")));
        }
        if record.forced {
            if record.reason.trim().is_empty() {
                return Err(RegistryError::Invalid("a forced promotion needs a reason".into()));
            }
        } else {
            if record.metric.is_empty()
                || !record.score.is_finite()
                || !record.previous_score.is_finite()
            {
                return Err(RegistryError::Invalid(
                    "a promotion needs a metric and finite scores".into(),
                ));
            }
            if current != 0 && record.score <= record.previous_score {
                return Err(RegistryError::Refused(format!(
                    "version {v} scores {:.4} on {}, not above promoted version {current}'s {:.4}",
                    record.score, record.metric, record.previous_score
                )));
            }
        }
        self.index.tags.insert(PROMOTED.into(), v);
        self.index.promotions.push(record);
        self.save_index()?;
        Ok(self.info(v).expect("exists"))
    }

    /// Every promotion, oldest first.
    pub fn promotions(&self) -> &[Promotion] {
        &self.index.promotions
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
            promotion: self.index.promotions.iter().rev().find(|p| p.version == version).cloned(),
        })
    }

    /// Every version, oldest first.
    pub fn list(&self) -> Vec<PolicyInfo> {
        self.index.versions.iter().filter_map(|e| self.info(e.version)).collect()
    }

    /// The full snapshot of one version (bytes read from disk and re-verified).
    pub fn get(&self, version: u64) -> Result<PolicySnapshot, RegistryError> {
        let e = self
            .entry(version)
            .ok_or_else(|| RegistryError::NotFound(format!("version {version}")))?;
        let path = self.blob_path(&e.sha256);
        let onnx = std::fs::read(&path)
            .map_err(|source| RegistryError::Io { path: path.clone(), source })?;
        if sha256_hex(&onnx) != e.sha256 {
            return Err(RegistryError::Invalid(format!("{} is corrupt", path.display())));
        }
        let signature = hex::decode(&e.signature).map_err(|_| {
            RegistryError::Invalid(format!("version {version}: the stored signature is not hex"))
        })?;
        Ok(PolicySnapshot {
            version,
            sha256: e.sha256.clone(),
            onnx,
            manifest: e.manifest.clone(),
            iteration: e.iteration,
            tags: self.tags_of(version),
            signature,
            key_id: e.key_id.clone(),
            curriculum: gallop_proto::curriculum::to_wire(&e.curriculum),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_snapshot_keeps_its_curriculum_across_a_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Registry::open(dir.path()).unwrap();
        let levels = |v: &[u64]| gallop_proto::pb::LevelCounts { steps: v.to_vec() };
        let snap = PolicySnapshot {
            onnx: b"teacher".to_vec(),
            curriculum: [("gap".to_string(), levels(&[0, 3, 9])), ("rough".into(), levels(&[1]))]
                .into(),
            ..Default::default()
        };
        let v = r.publish(&snap).unwrap().version;
        let plain = r.publish(&PolicySnapshot { onnx: b"flat".to_vec(), ..Default::default() });
        drop(r);
        let r = Registry::open(dir.path()).unwrap();
        assert_eq!(r.get(v).unwrap().curriculum, snap.curriculum);
        assert!(r.get(plain.unwrap().version).unwrap().curriculum.is_empty());
        // It lives in the index beside the version (an older index without it opens too:
        // the field defaults to empty).
        let index = std::fs::read_to_string(dir.path().join("index.json")).unwrap();
        assert!(index.contains("curriculum"));
    }

    #[test]
    fn publish_tag_and_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Registry::open(dir.path()).unwrap();
        let snap = PolicySnapshot { onnx: b"model-a".to_vec(), iteration: 3, ..Default::default() };
        let a = r.publish(&snap).unwrap();
        assert_eq!(a.version, 1);
        let b =
            r.publish(&PolicySnapshot { onnx: b"model-b".to_vec(), ..Default::default() }).unwrap();
        assert_eq!(b.version, 2);
        // A retried publish (same bytes, same iteration) is the same version...
        assert_eq!(
            r.publish(&PolicySnapshot { onnx: b"model-b".to_vec(), ..Default::default() })
                .unwrap()
                .version,
            2
        );
        // ...the same bytes at another iteration are not (a resumed learner republishing).
        assert_eq!(
            r.publish(&PolicySnapshot {
                onnx: b"model-b".to_vec(),
                iteration: 7,
                ..Default::default()
            })
            .unwrap()
            .version,
            3
        );
        r.set_tag("stable", 1).unwrap();
        assert!(matches!(r.set_tag("stable", 9), Err(RegistryError::NotFound(_))));
        let bad = PolicySnapshot { onnx: b"x".to_vec(), sha256: "00".into(), ..Default::default() };
        assert!(matches!(r.publish(&bad), Err(RegistryError::Invalid(_))));
        drop(r);
        let r = Registry::open(dir.path()).unwrap();
        assert_eq!(r.resolve("latest"), Some(3));
        assert_eq!(r.resolve("stable"), Some(1));
        assert_eq!(r.get(1).unwrap().onnx, b"model-a");
        assert_eq!(r.get(1).unwrap().iteration, 3);
        // Retention: the newest 2 and the tagged version 1 stay, with their blobs only.
        let mut r = r.keep_versions(2);
        for k in 0..4u8 {
            r.publish(&PolicySnapshot {
                onnx: vec![b'c', k],
                iteration: 10 + k as u64,
                ..Default::default()
            })
            .unwrap();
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
        assert_eq!(r.resolve("stable"), Some(1));
        // No temp files remain.
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
            .collect();
        assert!(leftovers.is_empty());
    }

    fn scored(version: u64, previous: u64, score: f64, previous_score: f64) -> Promotion {
        Promotion {
            version,
            previous,
            score,
            previous_score,
            metric: "tracking".into(),
            by: "learner".into(),
            ..Default::default()
        }
    }

    #[test]
    fn promoted_moves_only_through_a_promotion_that_beats_it() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Registry::open(dir.path()).unwrap();
        for k in 0..3u8 {
            r.publish(&PolicySnapshot {
                onnx: vec![b'p', k],
                iteration: k as u64,
                ..Default::default()
            })
            .unwrap();
        }
        // Neither SetTag nor a publish can move it.
        assert!(matches!(r.set_tag(PROMOTED, 1), Err(RegistryError::Refused(_))));
        assert!(matches!(r.set_tag("latest", 1), Err(RegistryError::Invalid(_))));
        let tagged = PolicySnapshot {
            onnx: b"q".to_vec(),
            tags: vec![PROMOTED.into()],
            ..Default::default()
        };
        assert!(matches!(r.publish(&tagged), Err(RegistryError::Refused(_))));
        assert_eq!(r.resolve(PROMOTED), None);
        // The first promotion has nothing to beat; it still needs a metric and a score.
        assert!(matches!(
            r.promote(Promotion { metric: String::new(), ..scored(1, 0, 0.3, 0.0) }),
            Err(RegistryError::Invalid(_))
        ));
        assert!(matches!(r.promote(scored(1, 0, f64::NAN, 0.0)), Err(RegistryError::Invalid(_))));
        assert!(matches!(r.promote(scored(9, 0, 0.3, 0.0)), Err(RegistryError::NotFound(_))));
        assert_eq!(r.promote(scored(1, 0, 0.3, 0.0)).unwrap().promotion.unwrap().score, 0.3);
        // Not above the incumbent (ties included), or measured against a stale incumbent.
        assert!(matches!(r.promote(scored(2, 1, 0.3, 0.3)), Err(RegistryError::Refused(_))));
        assert!(matches!(r.promote(scored(2, 0, 0.9, 0.0)), Err(RegistryError::Refused(_))));
        assert!(
            matches!(r.promote(scored(1, 1, 0.9, 0.3)), Err(RegistryError::Refused(_))),
            "already promoted"
        );
        assert_eq!(r.resolve(PROMOTED), Some(1));
        r.promote(scored(3, 1, 0.5, 0.31)).unwrap();
        // An operator's rollback is forced and says why.
        let rollback = Promotion {
            version: 1,
            previous: 3,
            forced: true,
            by: "admin".into(),
            ..Default::default()
        };
        assert!(matches!(r.promote(rollback.clone()), Err(RegistryError::Invalid(_))));
        r.promote(Promotion { reason: "falls on the real robot".into(), ..rollback }).unwrap();
        // Kept across a reopen, in order, and the promoted version survives retention.
        drop(r);
        let mut r = Registry::open(dir.path()).unwrap().keep_versions(1);
        for k in 0..3u8 {
            r.publish(&PolicySnapshot { onnx: vec![b'z', k], ..Default::default() }).unwrap();
        }
        assert_eq!(r.resolve(PROMOTED), Some(1));
        let moves: Vec<(u64, u64, &str, bool)> = r
            .promotions()
            .iter()
            .map(|p| (p.previous, p.version, p.by.as_str(), p.forced))
            .collect();
        assert_eq!(
            moves,
            [(0, 1, "learner", false), (1, 3, "learner", false), (3, 1, "admin", true)]
        );
        let listed = r.list();
        let one = listed.iter().find(|p| p.version == 1).unwrap();
        assert_eq!(
            one.promotion.as_ref().unwrap().reason,
            "falls on the real robot",
            "List shows the latest move to it"
        );
        assert!(listed.iter().filter(|p| p.version != 1).all(|p| p.promotion.is_none()));
    }
}
