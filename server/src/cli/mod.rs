//! The offline subcommands of `freepush-server`: `config`, `simulate`,
//! `plan`, `bench` and `demo`. JSON in on stdin, JSON out on stdout; bad
//! input is one line on stderr naming the field, with exit code 2.
//!
//! `offline` holds `config`, `simulate` and `plan`; `rows` the bench's
//! scenarios and plants; `bench` the closed-loop runs and `demo`; `report`
//! what a run reports and how rows are summed up; `draws` the figures over
//! the draws of `bench --draws`. This module holds what they share.

use std::io::Read;
use std::time::Duration;

use freepush_config::ProtoDefaults;
use freepush_proto::v1 as pb;
use serde::{Deserialize, Serialize};

use crate::config::MpcMode;
use crate::controller::ControllerTuning;
pub use crate::error::CliError;
use crate::Config;

mod bench;
pub mod draws;
mod offline;
mod report;
mod rows;

pub use bench::{bench, demo, BenchController, BenchOutput, TemplateUse};
pub use offline::{config, plan, simulate};
pub use report::{
    report_of, summaries, BenchReport, Iterations, Latency, RowSummary, ScenarioReport, Seeding,
    SUMMARY_BEARING_DEG,
};
pub use rows::{rows, Row, DRAW_SPACING};

fn read_stdin() -> Result<String, CliError> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .map_err(|e| CliError::Runtime(format!("reading stdin: {e}")))?;
    Ok(text)
}

fn read_stdin_json<T: for<'de> Deserialize<'de>>() -> Result<T, CliError> {
    parse_json(&read_stdin()?)
}

/// Parses JSON, naming the path of a bad or unknown field.
pub fn parse_json<T: for<'de> Deserialize<'de>>(text: &str) -> Result<T, CliError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let e = freepush_config::json_error(e);
        if e.field.is_empty() {
            CliError::Input(format!("invalid input: {}", e.reason))
        } else {
            CliError::Input(e.to_string())
        }
    })
}

fn print_json<T: Serialize>(value: &T) -> Result<(), CliError> {
    print_text(&serde_json::to_string(value).map_err(|e| CliError::Runtime(e.to_string()))?)
}

fn print_text(text: &str) -> Result<(), CliError> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        // A closed pipe (`| head`) is the reader's choice, not a failure.
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(CliError::Runtime(format!("writing stdout: {e}")))
        }
        _ => Ok(()),
    }
}

/// The checked configuration of a partial `config` field.
fn resolve(config: Option<&pb::Config>, prefix: &str) -> Result<Config, CliError> {
    Config::from_proto(config, &ProtoDefaults::default()).map_err(|e| CliError::field(e, prefix))
}

fn check_finite(field: &str, values: &[f64]) -> Result<(), CliError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(CliError::Input(format!("{field}[{i}]: must be finite"))),
        None => Ok(()),
    }
}

/// The name of a mode as in JSON (`free`, `stable`).
pub fn mode_name(mode: MpcMode) -> &'static str {
    match mode {
        MpcMode::Free => "free",
        MpcMode::Stable => "stable",
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Loads a controller tuning file (partial JSON, `bench --tuning`), or the
/// defaults.
pub fn load_tuning(path: Option<&std::path::Path>) -> Result<ControllerTuning, CliError> {
    match path {
        None => Ok(ControllerTuning::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
            ControllerTuning::from_json(&text)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))
        }
    }
}

/// Loads a configuration file (partial JSON), or the defaults.
pub fn load_config(path: Option<&std::path::Path>) -> Result<Config, CliError> {
    match path {
        None => Ok(Config::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
            Config::from_json(&text).map_err(|e| CliError::Input(format!("{}: {e}", p.display())))
        }
    }
}
