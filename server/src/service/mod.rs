//! The gRPC service (issue 3). Placeholder until the service lands: the
//! offline commands work without it.

use crate::cli::CliError;

#[derive(clap::Args, Debug, Clone, Default)]
pub struct ServeArgs {}

impl ServeArgs {
    pub fn from_env() -> Self {
        Self {}
    }
}

pub fn serve(_args: ServeArgs) -> Result<(), CliError> {
    Err(CliError::Runtime(
        "the gRPC service is not built yet".into(),
    ))
}

pub fn worker_main() -> Result<(), CliError> {
    Err(CliError::Runtime(
        "the gRPC service is not built yet".into(),
    ))
}
