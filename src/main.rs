use clap::Parser;
use seeq::cli::{Cli, Command};

fn main() -> anyhow::Result<()> {
    seeq::allocator::tune();
    let cli = Cli::parse();
    cli.log_format.init();
    // Fault injection in test builds (`--features failpoints`, FAILPOINTS env var); nothing otherwise.
    let _faults = fail::FailScenario::setup();
    match cli.command {
        Command::DemoCheckpoint { out, preset, seed } => {
            let cfg = seeq::demo::write_random_checkpoint(&out, preset, seed)?;
            let params = seeq::model::manifest::parameter_count(&cfg);
            tracing::info!(dir = %out.display(), ?preset, params, "wrote a random checkpoint (a DEMO model, not SeeQ-3B)");
        }
        Command::Serve { config, args } => {
            let config: seeq::config::ServeConfig = seeq::config::load_layered(args, config.as_deref())?;
            let runtime = tokio::runtime::Runtime::new()?;
            let served = runtime.block_on(async {
                seeq::server::metrics::install_exporter(config.metrics_addr)?;
                tracing::info!(addr = %config.metrics_addr, "Prometheus metrics at GET /metrics");
                let listener = tokio::net::TcpListener::bind(config.grpc_addr).await?;
                let traces = config.otlp_endpoint.as_deref().map(seeq::server::trace::install).transpose()?;
                let loader = seeq::server::checkpoint_loader(&config);
                let served = seeq::server::serve(config, listener, loader, seeq::server::shutdown_signal()).await;
                if let Some(traces) = traces {
                    // The exporter sends what is buffered through the runtime's I/O: flush before it stops.
                    tokio::task::spawn_blocking(move || traces.shutdown()).await?;
                }
                served
            });
            // Drained: do not wait for blocking work still running (a checkpoint verification cut by the drain).
            runtime.shutdown_timeout(std::time::Duration::from_secs(1));
            served?;
        }
        Command::Bench(args) => {
            let runtime = tokio::runtime::Runtime::new()?;
            let reports = runtime.block_on(seeq::cli::bench::run(args.clone()))?;
            seeq::cli::bench::print(&args, &reports);
        }
        Command::Train { config, args } => {
            let config = seeq::config::load_layered(args, config.as_deref())?;
            seeq::train::trainer::Trainer::new(config)?.run()?;
        }
        Command::DemoDataset { out, fps, episodes, candidates } => {
            let lengths = (0..episodes).map(|e| (3 + e % 2) * fps as usize).collect();
            let spec = seeq::train::synthetic::SyntheticSpec::new(fps, lengths).with_candidates(candidates, 60, 1.0);
            seeq::train::synthetic::write_synthetic_dataset(&out, &spec)?;
            tracing::info!(dir = %out.display(), episodes, fps, "wrote a synthetic LeRobot v2.1 dataset");
        }
        Command::Eval(args) => {
            let report = seeq::cli::eval::run(&args)?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                seeq::cli::eval::print(&report);
            }
        }
        Command::Checkpoints { command } => {
            tokio::runtime::Runtime::new()?.block_on(seeq::cli::checkpoints::run(command))?;
        }
        Command::Sim { command } => seeq::cli::sim::run(&command)?,
        Command::Score { model, request } => {
            let loaded = model.load()?;
            let out = seeq::cli::score::run(&loaded, &request)?;
            println!("{}", serde_json::to_string(&out)?);
        }
    }
    Ok(())
}
