//! `freepush-server`: the gRPC MPC service (`serve`, the default) and the
//! offline commands `simulate`, `plan`, `bench` and `demo`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use freepush_server::cli::{self, CliError};

#[derive(Parser)]
#[command(
    name = "freepush-server",
    version,
    about = "Real-time MPC for free pushing with a differential-drive robot"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the gRPC API (the default when no subcommand is given).
    Serve(freepush_server::service::ServeArgs),
    /// Roll the model forward: JSON {"config", "x0", "u", "dt"} on stdin, {"x"} on stdout.
    Simulate,
    /// One cold-started MPC solve: JSON {"config", "state", "goal"} on stdin.
    Plan,
    /// Run the closed-loop reference scenarios and report latency.
    Bench {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Configuration file (JSON, same schema as the `config` field).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run only these scenarios (repeatable).
        #[arg(long = "scenario")]
        scenarios: Vec<String>,
    },
    /// One closed-loop push in-process, with progress and the outcome.
    Demo {
        /// Scenario name (see `bench`).
        #[arg(long, default_value = "left30_1.5m")]
        scenario: String,
        /// Configuration file (JSON).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Internal: a solver worker process speaking the worker protocol on stdin/stdout.
    #[command(hide = true)]
    Worker,
}

fn run(cli: Cli) -> Result<bool, CliError> {
    match cli.command {
        None => freepush_server::service::serve(freepush_server::service::ServeArgs::from_env())
            .map(|()| true),
        Some(Command::Serve(args)) => freepush_server::service::serve(args).map(|()| true),
        Some(Command::Worker) => freepush_server::service::worker_main().map(|()| true),
        Some(Command::Simulate) => cli::simulate().map(|()| true),
        Some(Command::Plan) => cli::plan().map(|()| true),
        Some(Command::Bench {
            json,
            config,
            scenarios,
        }) => cli::bench(cli::load_config(config.as_deref())?, &scenarios, json).map(|()| true),
        Some(Command::Demo { scenario, config }) => {
            cli::demo(cli::load_config(config.as_deref())?, &scenario)
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}
