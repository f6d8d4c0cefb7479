//! The checkpoint store on disk: `<store>/<version>/` for every verified version, holding the checkpoint's
//! files and the push record ([`MARKER_FILE`]); `<store>/.staging/` for pushes in flight, inside the store so
//! that committing a version is one rename on one file system. A version directory without a valid record is
//! not a stored version (a crash before the record was written leaves nothing that can be served).

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::push::{validate_version, MARKER_FILE};

/// Staging area for pushes in flight.
pub const STAGING_DIR: &str = ".staging";
/// The record of the activated version, so that a restart serves it.
pub const ACTIVE_FILE: &str = "active.json";

#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct ActiveRecord {
    version: String,
    activated_unix_ms: i64,
}

/// This machine's name (a pod's name under Kubernetes), for naming staging directories.
fn host_name() -> String {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let name: String = name.trim().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').collect();
    if name.is_empty() {
        "host".into()
    } else {
        name
    }
}

/// What a stored version's [`MARKER_FILE`] says: what was pushed, and when.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PushRecord {
    pub version: String,
    pub sha256: String,
    pub size: u64,
    pub pushed_unix_ms: i64,
}

impl PushRecord {
    pub fn new(version: String, sha256: String, size: u64) -> Self {
        let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0);
        Self { version, sha256, size, pushed_unix_ms: now }
    }
}

/// Why a staged checkpoint could not be committed.
#[derive(Debug, thiserror::Error)]
pub enum CommitError {
    #[error("version {0} appeared in the store during the push")]
    Exists(String),
    #[error("{0}")]
    Io(String),
}

/// The store at one root directory.
#[derive(Debug, Clone)]
pub struct Store {
    root: PathBuf,
}

impl Store {
    pub fn new(root: PathBuf) -> Self {
        Self { root }
    }

    /// Creates the store if needed and removes the staging directories of interrupted pushes: those of
    /// processes of this host that are gone, and any older than `stale_after` (replicas may share the store,
    /// so a younger one of another host may be a push in progress there).
    pub fn prepare(&self, stale_after: std::time::Duration) -> anyhow::Result<()> {
        let staging = self.root.join(STAGING_DIR);
        std::fs::create_dir_all(&staging)
            .map_err(|e| anyhow::anyhow!("creating the checkpoint store {}: {e}", self.root.display()))?;
        let host = host_name();
        for entry in std::fs::read_dir(&staging)?.filter_map(|e| e.ok()) {
            let name = entry.file_name().to_string_lossy().into_owned();
            let mut owner = name.splitn(3, '.');
            let (owner_host, owner_pid) = (owner.next().unwrap_or_default(), owner.next().unwrap_or_default());
            let gone = owner_host == host && !Path::new("/proc").join(owner_pid).exists();
            let age = entry.metadata().and_then(|m| m.modified()).ok().and_then(|t| t.elapsed().ok());
            if gone || age.is_none_or(|a| a > stale_after) {
                std::fs::remove_dir_all(entry.path())
                    .map_err(|e| anyhow::anyhow!("clearing {}: {e}", entry.path().display()))?;
            }
        }
        Ok(())
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The directory version `version` is (or would be) stored in.
    pub fn dir(&self, version: &str) -> PathBuf {
        self.root.join(version)
    }

    /// Whether anything occupies `version`'s directory (a stored version, or the leftovers of one).
    pub fn occupied(&self, version: &str) -> bool {
        self.dir(version).exists()
    }

    /// The record of stored version `version`, if it is one.
    pub fn record(&self, version: &str) -> Option<PushRecord> {
        let text = std::fs::read_to_string(self.dir(version).join(MARKER_FILE)).ok()?;
        serde_json::from_str::<PushRecord>(&text).ok().filter(|r| r.version == version)
    }

    /// The version last activated, if it is (still) a stored version.
    pub fn active(&self) -> Option<String> {
        let text = std::fs::read_to_string(self.root.join(ACTIVE_FILE)).ok()?;
        let record: ActiveRecord = serde_json::from_str(&text).ok()?;
        self.record(&record.version).map(|r| r.version)
    }

    /// Records `version` as the active one (atomically and durably), or, for a model that is not in the store
    /// (the configured checkpoint), clears the record so that a restart serves the configured one.
    pub fn set_active(&self, version: &str) -> std::io::Result<()> {
        let path = self.root.join(ACTIVE_FILE);
        if self.record(version).is_none() {
            return match std::fs::remove_file(&path) {
                Ok(()) => crate::durable::sync_dir(&self.root),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
                Err(e) => Err(e),
            };
        }
        let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0);
        let record = ActiveRecord { version: version.to_string(), activated_unix_ms: now };
        crate::durable::write_file(&path, &serde_json::to_vec_pretty(&record)?)
    }

    /// Every stored version, by push time.
    pub fn versions(&self) -> Vec<PushRecord> {
        let Ok(dir) = std::fs::read_dir(&self.root) else { return Vec::new() };
        let mut out: Vec<PushRecord> = dir
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_str().map(String::from))
            .filter(|name| validate_version(name).is_ok())
            .filter_map(|name| self.record(&name))
            .collect();
        out.sort_by(|a, b| (a.pushed_unix_ms, &a.version).cmp(&(b.pushed_unix_ms, &b.version)));
        out
    }

    /// A fresh staging directory for a push of `version`, removed when dropped.
    pub fn stage(&self, version: &str) -> std::io::Result<Staging> {
        // `<host>.<pid>.<version>.<nonce>`: whose push it is, for `prepare` on a shared store.
        let name = format!("{}.{}.{version}.{:016x}", host_name(), std::process::id(), rand::random::<u64>());
        let root = self.root.join(STAGING_DIR).join(name);
        std::fs::create_dir_all(&root)?;
        Ok(Staging { root })
    }

    /// Moves a verified checkpoint directory (inside a staging directory) into the store under `record`:
    /// the record and every file are flushed to disk first, then one rename publishes the version.
    pub fn commit(&self, checkpoint: &Path, record: &PushRecord) -> Result<PathBuf, CommitError> {
        let io = |what: &str, e: std::io::Error| CommitError::Io(format!("{what}: {e}"));
        let marker = serde_json::to_vec_pretty(record).map_err(|e| CommitError::Io(e.to_string()))?;
        std::fs::write(checkpoint.join(MARKER_FILE), marker).map_err(|e| io("writing the push record", e))?;
        crate::durable::sync_tree(checkpoint).map_err(|e| io("flushing the checkpoint to disk", e))?;
        let stored = self.dir(&record.version);
        if stored.exists() {
            return Err(CommitError::Exists(record.version.clone()));
        }
        crate::durable::rename(checkpoint, &stored).map_err(|e| io("moving the checkpoint into the store", e))?;
        Ok(stored)
    }
}

/// A push's staging directory, removed when dropped (the verified checkpoint has been moved out by then).
pub struct Staging {
    root: PathBuf,
}

impl Staging {
    /// Where the upload is written.
    pub fn payload(&self) -> PathBuf {
        self.root.join("payload.tar")
    }

    /// Where the upload is unpacked.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.root) {
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!(dir = %self.root.display(), error = %e, "could not remove a staging directory");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_committed_version_is_listed_and_a_directory_without_a_record_is_not() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path().join("store"));
        store.prepare(std::time::Duration::from_secs(3600)).unwrap();
        let staging = store.stage("v1").unwrap();
        std::fs::create_dir_all(staging.checkpoint()).unwrap();
        std::fs::write(staging.checkpoint().join("config.json"), "{}").unwrap();
        let record = PushRecord::new("v1".into(), "ab".repeat(32), 2);
        let stored = store.commit(&staging.checkpoint(), &record).unwrap();
        assert_eq!(stored, store.dir("v1"));
        drop(staging);
        // Leftovers of a crash before the record: not a version.
        std::fs::create_dir_all(store.dir("half")).unwrap();
        assert_eq!(store.versions(), vec![record.clone()]);
        assert_eq!(store.record("v1"), Some(record));
        assert!(store.record("half").is_none() && store.occupied("half"));
        // Committing over an existing version is refused.
        let again = store.stage("v1").unwrap();
        std::fs::create_dir_all(again.checkpoint()).unwrap();
        let err = store.commit(&again.checkpoint(), &PushRecord::new("v1".into(), "cd".repeat(32), 2));
        assert!(matches!(err, Err(CommitError::Exists(_))));
    }

    #[test]
    fn preparing_clears_interrupted_pushes_and_keeps_other_replicas_pushes_in_progress() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::new(dir.path().to_path_buf());
        let hour = std::time::Duration::from_secs(3600);
        store.prepare(hour).unwrap();
        let staging = dir.path().join(STAGING_DIR);
        let mine = store.stage("v1").unwrap(); // this (live) process's push in progress
        let crashed = staging.join(format!("{}.999999999.v2.00", host_name())); // a process of this host, gone
        let other = staging.join("another-replica.1.v3.00"); // another host's push, young
        for d in [&crashed, &other] {
            std::fs::create_dir_all(d).unwrap();
        }
        store.prepare(hour).unwrap();
        let left: std::collections::BTreeSet<String> =
            std::fs::read_dir(&staging).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert_eq!(left.len(), 2, "{left:?}");
        assert!(!crashed.exists() && other.exists(), "{left:?}");
        // Older than a push's time budget: nobody's push in progress.
        store.prepare(std::time::Duration::ZERO).unwrap();
        assert_eq!(std::fs::read_dir(&staging).unwrap().count(), 0);
        drop(mine);
    }
}
