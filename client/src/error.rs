//! The client's error type: every failure keeps what the server said (the
//! gRPC status code and message) or what went wrong locally.

use std::time::Duration;

/// Everything the client library can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The server address could not be parsed as a URI.
    #[error("invalid server address `{address}`: {reason}")]
    InvalidAddress { address: String, reason: String },

    /// No connection could be made within the connect options.
    #[error("cannot connect to {address} after {attempts} attempt(s): {reason}")]
    Connect {
        address: String,
        attempts: u32,
        reason: String,
    },

    /// The server answered a call with a non-OK gRPC status.
    #[error("{}: {message}", code_name(*.code))]
    Status { code: tonic::Code, message: String },

    /// The control stream ended (cleanly) while a reply was awaited.
    #[error("the control stream was closed by the server")]
    StreamClosed,

    /// A reply did not arrive in time.
    #[error("no reply within {0:?}")]
    Timeout(Duration),

    /// Local input the client refuses before sending (bad builder value,
    /// malformed JSON, wrong vector length).
    #[error("{0}")]
    Input(String),

    /// Starting or talking to a local server process failed.
    #[error("local server: {0}")]
    LocalServer(String),

    /// I/O outside gRPC (files, pipes).
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
}

impl From<freepush_model::ParamError> for Error {
    fn from(e: freepush_model::ParamError) -> Self {
        Error::Input(e.to_string())
    }
}

impl Error {
    /// The gRPC status code, when the server sent one.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            Error::Status { code, .. } => Some(*code),
            _ => None,
        }
    }

    /// The gRPC status message, when the server sent one.
    pub fn message(&self) -> Option<&str> {
        match self {
            Error::Status { message, .. } => Some(message),
            _ => None,
        }
    }

    /// Whether the failure looks like a broken transport (server gone,
    /// connection reset) rather than an answer: those are worth a reconnect.
    pub fn is_transport(&self) -> bool {
        match self {
            Error::Connect { .. } | Error::StreamClosed => true,
            Error::Status { code, message } => match code {
                tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled => true,
                tonic::Code::Internal => {
                    let m = message.to_ascii_lowercase();
                    m.contains("h2") || m.contains("transport") || m.contains("connection")
                }
                _ => false,
            },
            _ => false,
        }
    }

    pub(crate) fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            context: context.into(),
            source,
        }
    }
}

impl From<tonic::Status> for Error {
    fn from(status: tonic::Status) -> Self {
        Error::Status {
            code: status.code(),
            message: status.message().to_string(),
        }
    }
}

/// The canonical upper-case name of a gRPC code (`INVALID_ARGUMENT`).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Result with the client's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_keeps_code_and_message() {
        let e: Error =
            tonic::Status::invalid_argument("config.mpc.horizon: must be in [2, 200]").into();
        assert_eq!(e.code(), Some(tonic::Code::InvalidArgument));
        assert_eq!(e.message(), Some("config.mpc.horizon: must be in [2, 200]"));
        assert_eq!(
            e.to_string(),
            "INVALID_ARGUMENT: config.mpc.horizon: must be in [2, 200]"
        );
        assert!(!e.is_transport());
    }

    #[test]
    fn transport_failures_are_recognised() {
        let e: Error = tonic::Status::unavailable("connection refused").into();
        assert!(e.is_transport());
        assert!(Error::StreamClosed.is_transport());
        assert!(!Error::Input("x".into()).is_transport());
    }
}
