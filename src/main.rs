use clap::Parser;
use seeq::cli::{Cli, Command};

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    match Cli::parse().command {
        Command::DemoCheckpoint { out, preset, seed } => {
            let cfg = seeq::demo::write_random_checkpoint(&out, preset, seed)?;
            let params = seeq::model::manifest::parameter_count(&cfg);
            tracing::info!(dir = %out.display(), ?preset, params, "wrote a random checkpoint (a DEMO model, not SeeQ-3B)");
        }
        Command::Score { model, request } => {
            let loaded = model.load()?;
            let out = seeq::cli::score::run(&loaded, &request)?;
            println!("{}", serde_json::to_string(&out)?);
        }
    }
    Ok(())
}
