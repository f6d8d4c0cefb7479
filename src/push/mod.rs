//! The checkpoint push protocol, shared by the server that receives checkpoints (`server::admin`) and the tools
//! that send them (`seeq train --push`, `seeq checkpoints`): version names, the archive (`archive`), the chunk
//! limit, admin-token files, and the client with its retries (`client`).
//!
//! A push is one client-streaming `PushCheckpoint` call: a header (version, sha256 and size of the payload,
//! stage-only flag), then the payload in chunks of at most [`MAX_CHUNK_BYTES`]. The payload is a deterministic
//! tar of the checkpoint directory's serving files (see [`archive`]).

pub mod archive;
pub mod client;

use std::path::Path;

pub use archive::{archive_bytes, archive_digest, checkpoint_files, unpack, write_archive, UnpackError};
pub use client::{push_checkpoint, AdminClient, PushError, PushOptions, PushReceipt};

/// Largest chunk message the server decodes.
pub const MAX_CHUNK_BYTES: usize = 4 << 20;
/// Shortest admin token accepted.
pub const MIN_ADMIN_TOKEN_LEN: usize = 16;
/// Longest version name.
pub const MAX_VERSION_LEN: usize = 128;
/// The record a server writes into each stored version's directory; no pushed file may take its name.
pub const MARKER_FILE: &str = "seeq-push.json";

/// Checks that `version` can name a stored checkpoint: 1 to [`MAX_VERSION_LEN`] characters of
/// `[A-Za-z0-9._+-]`, not starting with '.' (so never "", ".", ".." nor a path).
pub fn validate_version(version: &str) -> Result<(), String> {
    if version.is_empty() {
        return Err("version: must not be empty".into());
    }
    if version.len() > MAX_VERSION_LEN {
        return Err(format!("version: {} characters, the limit is {MAX_VERSION_LEN}", version.len()));
    }
    if let Some(c) = version.chars().find(|c| !(c.is_ascii_alphanumeric() || "._+-".contains(*c))) {
        return Err(format!("version {version:?}: the character {c:?} is not allowed (only A-Z a-z 0-9 . _ + -)"));
    }
    if version.starts_with('.') {
        return Err(format!("version {version:?}: must not start with '.'"));
    }
    Ok(())
}

/// A header's sha256, lowercased; 64 hex digits.
pub fn parse_sha256(s: &str) -> Result<String, String> {
    if s.len() != 64 || !s.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(format!("header.sha256: must be 64 hex digits, got {:?}", s.chars().take(80).collect::<String>()));
    }
    Ok(s.to_ascii_lowercase())
}

/// Lowercase hex of a digest.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Tokens of a file: one per line, blank lines and '#' comments ignored.
pub fn read_token_file(path: &Path) -> anyhow::Result<Vec<String>> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading token file {}: {e}", path.display()))?;
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from).collect())
}

/// Reads the admin tokens of `path`: at least one, each of at least [`MIN_ADMIN_TOKEN_LEN`] characters.
pub fn read_admin_tokens(path: &Path) -> anyhow::Result<Vec<String>> {
    let tokens = read_token_file(path)?;
    if tokens.is_empty() {
        anyhow::bail!("admin token file {} has no token", path.display());
    }
    if let Some(short) = tokens.iter().find(|t| t.chars().count() < MIN_ADMIN_TOKEN_LEN) {
        anyhow::bail!(
            "admin token file {}: a token of {} characters; admin tokens need at least {MIN_ADMIN_TOKEN_LEN}",
            path.display(),
            short.chars().count()
        );
    }
    Ok(tokens)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_safe_path_components() {
        for ok in ["v1", "step-000100", "2024.06.01_a", "v1+rc.2", "a..b"] {
            assert!(validate_version(ok).is_ok(), "{ok}");
        }
        for bad in ["", ".", "..", ".hidden", "a/b", "../x", "a\\b", "v 1", "ü", &"x".repeat(129)] {
            assert!(validate_version(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn sha256_must_be_64_hex_digits() {
        assert_eq!(parse_sha256(&"AB".repeat(32)).unwrap(), "ab".repeat(32));
        assert!(parse_sha256("abc").is_err());
        assert!(parse_sha256(&"g".repeat(64)).is_err());
    }

    #[test]
    fn admin_token_files_need_a_long_enough_token() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("admin");
        std::fs::write(&path, "# the trainer\n\n  admin-token-0123456789  \n").unwrap();
        assert_eq!(read_admin_tokens(&path).unwrap(), ["admin-token-0123456789"]);
        std::fs::write(&path, "short\n").unwrap();
        assert!(read_admin_tokens(&path).unwrap_err().to_string().contains("at least 16"));
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(read_admin_tokens(&path).unwrap_err().to_string().contains("no token"));
    }
}
