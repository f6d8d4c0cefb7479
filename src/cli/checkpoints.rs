//! `seeq checkpoints list|activate|rollback`: the by-hand part of rolling critics out, against a server's
//! `seeq.v1.CheckpointService` (a staged push is activated here after someone looked at it; a bad one is
//! rolled back). With a shared checkpoint store, the other replicas follow within `store_poll_s`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};

use crate::proto::v1 as pb;
use crate::push::{AdminClient, PushOptions};

#[derive(Debug, Clone, Subcommand)]
pub enum CheckpointsCommand {
    /// The versions the server can activate: the serving one, the instant-rollback one, the staged ones.
    List {
        #[command(flatten)]
        server: AdminServer,
        /// Print the server's answer as JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Make a listed version the serving model (a stored one is loaded and warmed up first).
    Activate {
        /// A version from `seeq checkpoints list`.
        version: String,
        #[command(flatten)]
        server: AdminServer,
    },
    /// Serve the version that served before the current one again (instant: it is still in memory).
    Rollback {
        #[command(flatten)]
        server: AdminServer,
    },
}

/// Which server, and the admin credentials.
#[derive(Debug, Clone, Args)]
pub struct AdminServer {
    /// The server: host:port, or https://host:port for TLS.
    #[arg(long)]
    pub server: String,
    /// File holding the server's admin token (the first token of the file is used).
    #[arg(long, env = "SEEQ_ADMIN_TOKEN_FILE")]
    pub admin_token_file: PathBuf,
    /// PEM file of the CA to trust for the server's certificate (turns TLS on for a bare host:port).
    #[arg(long)]
    pub ca_file: Option<PathBuf>,
    /// Name the server's certificate must carry, when not the server's host.
    #[arg(long)]
    pub tls_name: Option<String>,
}

impl AdminServer {
    async fn connect(&self) -> anyhow::Result<AdminClient> {
        let token = crate::push::read_token_file(&self.admin_token_file)?
            .into_iter()
            .next()
            .with_context(|| format!("admin token file {} has no token", self.admin_token_file.display()))?;
        let options = PushOptions::with_tls_files(self.ca_file.as_deref(), self.tls_name.as_deref())?;
        AdminClient::connect(&self.server, &token, &options).await
    }
}

/// A refused call, said so that the operator knows what to do.
fn refused(what: &str, server: &str, status: tonic::Status) -> anyhow::Error {
    let hint = match status.code() {
        tonic::Code::Unauthenticated | tonic::Code::PermissionDenied => {
            " (check --admin-token-file against the server's admin_token_file)"
        }
        tonic::Code::NotFound => " (`seeq checkpoints list` shows the versions it has)",
        tonic::Code::Unavailable => " (the server is starting, draining or unreachable; retry)",
        _ => "",
    };
    anyhow::anyhow!("{what} on {server}: {:?}: {}{hint}", status.code(), status.message())
}

/// Runs one `seeq checkpoints` command; what it prints goes to stdout.
pub async fn run(command: CheckpointsCommand) -> anyhow::Result<()> {
    match command {
        CheckpointsCommand::List { server, json } => {
            let listed = server.connect().await?.list().await.map_err(|s| refused("listing", &server.server, s))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&list_json(&listed))?);
            } else {
                print!("{}", list_table(&listed));
            }
        }
        CheckpointsCommand::Activate { version, server } => {
            let reply = server
                .connect()
                .await?
                .activate(&version)
                .await
                .map_err(|s| refused(&format!("activating {version}"), &server.server, s))?;
            println!("{}", activated(&reply));
        }
        CheckpointsCommand::Rollback { server } => {
            let mut client = server.connect().await?;
            let listed = client.list().await.map_err(|s| refused("listing", &server.server, s))?;
            if listed.previous_version.is_empty() {
                anyhow::bail!(
                    "{} has no previous version to roll back to (it has served only {:?} since it started); \
                     activate a listed version by name with `seeq checkpoints activate VERSION`",
                    server.server,
                    listed.active_version
                );
            }
            let reply = client
                .activate(&listed.previous_version)
                .await
                .map_err(|s| refused(&format!("rolling back to {}", listed.previous_version), &server.server, s))?;
            println!("rolled back: {}", activated(&reply));
        }
    }
    Ok(())
}

fn activated(reply: &pb::ActivateCheckpointResponse) -> String {
    match reply.previous_version.as_str() {
        "" => format!("{} was already serving", reply.version),
        previous => format!("serving {} (was {previous})", reply.version),
    }
}

/// Milliseconds since the Unix epoch as RFC 3339 UTC; empty for 0 (never pushed).
fn pushed_at(unix_ms: i64) -> String {
    match unix_ms {
        0 => String::new(),
        ms => chrono::DateTime::from_timestamp_millis(ms)
            .map(|t| t.to_rfc3339_opts(chrono::SecondsFormat::Secs, true))
            .unwrap_or_default(),
    }
}

fn list_json(listed: &pb::ListCheckpointsResponse) -> serde_json::Value {
    let checkpoints: Vec<serde_json::Value> = listed
        .checkpoints
        .iter()
        .map(|c| {
            serde_json::json!({
                "version": c.version,
                "active": c.active,
                "loaded": c.loaded,
                "stored": c.stored,
                "sha256": c.sha256,
                "size": c.size,
                "pushed_unix_ms": c.pushed_unix_ms,
                "pushed_at": pushed_at(c.pushed_unix_ms),
            })
        })
        .collect();
    serde_json::json!({
        "active_version": listed.active_version,
        "previous_version": listed.previous_version,
        "checkpoints": checkpoints,
    })
}

fn list_table(listed: &pb::ListCheckpointsResponse) -> String {
    let rows: Vec<[String; 5]> = listed
        .checkpoints
        .iter()
        .map(|c| {
            let state = if c.active {
                "serving"
            } else if c.version == listed.previous_version {
                "previous"
            } else if c.stored {
                "staged"
            } else {
                "loaded"
            };
            let size = if c.size == 0 { String::new() } else { format!("{:.1} MiB", c.size as f64 / 1048576.0) };
            let sha = c.sha256.get(..12).unwrap_or_default().to_string();
            [c.version.clone(), state.into(), pushed_at(c.pushed_unix_ms), size, sha]
        })
        .collect();
    let header = ["VERSION", "STATE", "PUSHED (UTC)", "SIZE", "SHA256"].map(String::from);
    let widths: Vec<usize> =
        (0..header.len()).map(|i| rows.iter().chain([&header]).map(|r| r[i].len()).max().unwrap_or(0)).collect();
    let mut out = String::new();
    for row in std::iter::once(&header).chain(&rows) {
        let cells: Vec<String> = row.iter().zip(&widths).map(|(cell, w)| format!("{cell:<w$}")).collect();
        out.push_str(cells.join("  ").trim_end());
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn listed() -> pb::ListCheckpointsResponse {
        let info = |version: &str, active, stored, ms| pb::CheckpointInfo {
            version: version.into(),
            active,
            loaded: active,
            stored,
            sha256: if stored { "ab".repeat(32) } else { String::new() },
            size: if stored { 3 << 20 } else { 0 },
            pushed_unix_ms: ms,
        };
        pb::ListCheckpointsResponse {
            checkpoints: vec![
                info("run-1-step-000010", false, true, 1_766_102_400_000),
                info("run-1-step-000020", true, true, 1_766_102_460_000),
                info("checkpoint", false, false, 0),
            ],
            active_version: "run-1-step-000020".into(),
            previous_version: "checkpoint".into(),
        }
    }

    #[test]
    fn the_table_names_each_versions_state_in_aligned_columns() {
        let table = list_table(&listed());
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(lines[1].starts_with("run-1-step-000010  staged    2025-12-19T00:00:00Z  3.0 MiB  abababababab"));
        assert!(lines[2].contains(" serving "));
        assert_eq!(lines[3].split_whitespace().collect::<Vec<_>>(), ["checkpoint", "previous"]);
        let state_column = lines[0].find("STATE").unwrap();
        assert!(lines[1..].iter().all(|l| l[state_column - 2..state_column].trim().is_empty()));
    }

    #[test]
    fn the_json_keeps_every_field_and_adds_the_time_in_rfc3339() {
        let json = list_json(&listed());
        assert_eq!(json["active_version"], "run-1-step-000020");
        assert_eq!(json["previous_version"], "checkpoint");
        assert_eq!(json["checkpoints"][0]["pushed_at"], "2025-12-19T00:00:00Z");
        assert_eq!(json["checkpoints"][2]["pushed_at"], "");
        assert_eq!(json["checkpoints"][1]["size"], 3 << 20);
    }
}
