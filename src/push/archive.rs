//! The push payload: a tar whose bytes depend only on the names and contents of the checkpoint's serving files
//! (config.json, the weights: model.safetensors, or model.safetensors.index.json and its shards,
//! tokenizer.json, norm_stats.json; nothing else, so optimizer state never travels). The sender builds it twice
//! from the files (once to hash it, once to send it), so it is never copied to disk or held in memory whole;
//! the receiver unpacks plain files only.

use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::MARKER_FILE;
use crate::model::checkpoint::{is_plain_file_name, WEIGHTS_INDEX_FILE};
use crate::model::CheckpointFiles;

/// The files of the checkpoint at `dir` that are pushed, as (archive name, path), sorted by name.
pub fn checkpoint_files(dir: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let files = CheckpointFiles::from_dir(dir)?;
    let mut out = Vec::new();
    for path in [files.config, files.tokenizer, files.norm_stats].into_iter().chain(files.weights) {
        let rel = path.strip_prefix(dir).unwrap_or(&path);
        let name = rel.to_str().filter(|n| !n.contains('/') && !n.contains('\\')).ok_or_else(|| {
            anyhow::anyhow!("{}: checkpoint files must sit directly in the directory", path.display())
        })?;
        out.push((name.to_string(), path.clone()));
    }
    let index = dir.join(WEIGHTS_INDEX_FILE);
    if index.is_file() {
        out.push((WEIGHTS_INDEX_FILE.to_string(), index));
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Writes the push payload for `files`: a tar whose bytes depend only on the files' names and contents.
pub fn write_archive(files: &[(String, PathBuf)], out: impl Write) -> std::io::Result<()> {
    let mut builder = tar::Builder::new(out);
    builder.mode(tar::HeaderMode::Deterministic);
    for (name, path) in files {
        builder.append_path_with_name(path, name)?;
    }
    builder.into_inner()?.flush()
}

/// The payload of the checkpoint at `dir`, in memory (small checkpoints and tests).
pub fn archive_bytes(dir: &Path) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    write_archive(&checkpoint_files(dir)?, &mut out)?;
    Ok(out)
}

/// SHA-256 (lowercase hex) and size of the payload for `files`, without keeping it.
pub fn archive_digest(files: &[(String, PathBuf)]) -> std::io::Result<(String, u64)> {
    struct Hashing(Sha256, u64);
    impl Write for Hashing {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.update(buf);
            self.1 += buf.len() as u64;
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let mut h = Hashing(Sha256::new(), 0);
    write_archive(files, &mut h)?;
    Ok((super::hex(&h.0.finalize()), h.1))
}

/// Why an archive could not be unpacked: its contents (the sender's fault), or the disk (the receiver's).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UnpackError {
    #[error("{0}")]
    Invalid(String),
    #[error("{0}")]
    Io(String),
}

/// Unpacks the payload archive into `dest`: regular files with plain names only (a leading "./" and a "."
/// directory entry, as `tar -C dir .` writes them, are accepted). Returns the file names.
pub fn unpack(archive: &Path, dest: &Path) -> Result<Vec<String>, UnpackError> {
    unpack_with(archive, |name| std::fs::File::create_new(dest.join(name)))
}

/// [`unpack`], each file written to what `create` opens for its name.
fn unpack_with<W: std::io::Write>(
    archive: &Path,
    mut create: impl FnMut(&str) -> std::io::Result<W>,
) -> Result<Vec<String>, UnpackError> {
    use UnpackError::{Invalid, Io};
    let file = std::fs::File::open(archive).map_err(|e| Io(format!("opening the payload: {e}")))?;
    let mut archive = tar::Archive::new(std::io::BufReader::new(file));
    let mut names = Vec::new();
    let mut seen = HashSet::new();
    let entries = archive.entries().map_err(|e| Invalid(format!("the payload is not a tar archive: {e}")))?;
    for entry in entries {
        let mut entry = entry.map_err(|e| Invalid(format!("the payload is not a valid tar archive: {e}")))?;
        let kind = entry.header().entry_type();
        let raw = entry.path().map_err(|e| Invalid(format!("archive entry with an unreadable name: {e}")))?;
        let raw = raw.to_string_lossy().into_owned();
        let name = raw.strip_prefix("./").unwrap_or(&raw).trim_end_matches('/');
        if kind.is_pax_global_extensions() || (kind.is_dir() && (name.is_empty() || name == ".")) {
            continue;
        }
        if !kind.is_file() {
            return Err(Invalid(format!(
                "archive entry {raw:?} is not a regular file (type {kind:?}); send plain files only"
            )));
        }
        validate_file_name(name).map_err(|m| Invalid(format!("archive entry {raw:?}: {m}")))?;
        if !seen.insert(name.to_string()) {
            return Err(Invalid(format!("archive has {name:?} twice")));
        }
        let mut out = create(name).map_err(|e| Io(format!("writing {name}: {e}")))?;
        std::io::copy(&mut entry, &mut out).map_err(|e| match e.kind() {
            // A short or corrupt entry is the archive's fault; anything else is the disk's.
            std::io::ErrorKind::UnexpectedEof | std::io::ErrorKind::InvalidData => {
                Invalid(format!("unpacking {name}: {e}"))
            }
            _ => Io(format!("unpacking {name}: {e}")),
        })?;
        names.push(name.to_string());
    }
    if names.is_empty() {
        return Err(Invalid("the archive has no files".into()));
    }
    Ok(names)
}

fn validate_file_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.starts_with('.') || name.contains('/') || name.contains('\\') {
        return Err("file names must be plain names, not paths (no '/', no leading '.')".into());
    }
    if !is_plain_file_name(name) {
        return Err("only the characters A-Z a-z 0-9 . _ + - are allowed in file names".into());
    }
    if name == MARKER_FILE {
        return Err(format!("{MARKER_FILE} is reserved for the server"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity/checkpoint")
    }

    #[test]
    fn the_payload_is_a_deterministic_tar_of_the_serving_files() {
        let dir = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(fixture()).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
        }
        std::fs::write(dir.path().join("optimizer.safetensors"), b"not pushed").unwrap();
        let files = checkpoint_files(dir.path()).unwrap();
        let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["config.json", "model.safetensors", "norm_stats.json", "tokenizer.json"]);
        let bytes = archive_bytes(dir.path()).unwrap();
        let (sha, size) = archive_digest(&files).unwrap();
        assert_eq!(size, bytes.len() as u64);
        let want = crate::push::hex(&Sha256::digest(&bytes));
        assert_eq!(sha, want);
        // Same contents elsewhere, other mtimes: same payload.
        std::thread::sleep(std::time::Duration::from_millis(20));
        std::fs::write(dir.path().join("config.json"), std::fs::read(fixture().join("config.json")).unwrap()).unwrap();
        assert_eq!(
            archive_digest(&checkpoint_files(dir.path()).unwrap()).unwrap(),
            archive_digest(&checkpoint_files(&fixture()).unwrap()).unwrap()
        );
        let mut archive = tar::Archive::new(&bytes[..]);
        let entries: Vec<String> =
            archive.entries().unwrap().map(|e| e.unwrap().path().unwrap().display().to_string()).collect();
        assert_eq!(entries, names);
    }

    fn archive(entries: &[(&str, tar::EntryType, &[u8])]) -> tempfile::NamedTempFile {
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut builder = tar::Builder::new(file.reopen().unwrap());
        for (name, kind, data) in entries {
            let mut header = tar::Header::new_gnu();
            header.set_entry_type(*kind);
            header.set_size(data.len() as u64);
            header.set_mode(0o644);
            // set_path refuses "..", so write the raw name as a hostile archive would.
            let raw = &mut header.as_old_mut().name;
            raw[..name.len()].copy_from_slice(name.as_bytes());
            header.set_cksum();
            builder.append(&header, *data).unwrap();
        }
        builder.finish().unwrap();
        file
    }

    #[test]
    fn archives_may_hold_plain_files_only() {
        use tar::EntryType::{Directory, Regular, Symlink};
        let dest = tempfile::tempdir().unwrap();
        let ok = archive(&[("./", Directory, b""), ("./config.json", Regular, b"{}"), ("b.json", Regular, b"1")]);
        assert_eq!(unpack(ok.path(), dest.path()).unwrap(), vec!["config.json", "b.json"]);
        assert_eq!(std::fs::read(dest.path().join("config.json")).unwrap(), b"{}");
        for (entries, want) in [
            (vec![("../evil", Regular, &b"x"[..])], "not paths"),
            (vec![("sub/file", Regular, &b"x"[..])], "not paths"),
            (vec![("link", Symlink, &b""[..])], "not a regular file"),
            (vec![("sub", Directory, &b""[..])], "not a regular file"),
            (vec![("a", Regular, &b"1"[..]), ("a", Regular, &b"2"[..])], "twice"),
            (vec![(MARKER_FILE, Regular, &b"{}"[..])], "reserved"),
            (vec![], "no files"),
        ] {
            let dest = tempfile::tempdir().unwrap();
            let err = unpack(archive(&entries).path(), dest.path()).unwrap_err();
            assert!(matches!(err, UnpackError::Invalid(_)) && err.to_string().contains(want), "{entries:?}: {err}");
            assert!(!dest.path().parent().unwrap().join("evil").exists());
        }
    }

    #[test]
    fn a_full_disk_is_the_servers_fault_not_the_archives() {
        let dir = tempfile::tempdir().unwrap();
        let payload = dir.path().join("payload.tar");
        std::fs::write(&payload, archive_bytes(&fixture()).unwrap()).unwrap();
        // /dev/full answers every write with ENOSPC.
        let full = |_: &str| std::fs::OpenOptions::new().write(true).open("/dev/full");
        match unpack_with(&payload, full) {
            Err(UnpackError::Io(message)) => assert!(message.contains("No space left"), "{message}"),
            other => panic!("a full disk must be an I/O error, got {other:?}"),
        }
    }
}
