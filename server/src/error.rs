//! Failures of the server's commands (offline subcommands and `serve`),
//! with the exit code each maps to.

use freepush_model::ParamError;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad input (a field, a flag, a file): exit code 2.
    #[error("{0}")]
    Input(String),
    /// Anything else: exit code 1.
    #[error("{0}")]
    Runtime(String),
}

impl CliError {
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::Input(_) => 2,
            CliError::Runtime(_) => 1,
        }
    }

    /// A refused field, as one line naming it under `prefix`.
    pub fn field(e: ParamError, prefix: &str) -> Self {
        CliError::Input(e.under(prefix).to_string())
    }
}
