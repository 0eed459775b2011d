//! Who may use the server: the TLS and token options of `serve`, and the
//! rule that it is not open to a network by accident.
//!
//! On a loopback address the server may run open (the default, for a
//! robot's own computer). On any other address it must authenticate its
//! clients, by tokens (`--auth-token-file`) or by mutual TLS
//! (`--tls-client-ca`), unless `--insecure` says that it is meant to be
//! open. TLS without either only encrypts: anyone could still connect, so
//! it does not count. Tokens without TLS are allowed (a mesh may encrypt)
//! but warned about: they then cross the network in clear text.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio_rustls::rustls::ServerConfig;

use super::auth::TokenFile;
use super::tls::{self, TlsFiles};
use crate::error::CliError;

/// The security options of `freepush-server serve`.
#[derive(clap::Args, Debug, Clone)]
pub struct SecurityArgs {
    /// Serve TLS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, env = "FREEPUSH_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "FREEPUSH_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: let in only clients whose certificate is signed by
    /// this CA (PEM); needs --tls-cert.
    #[arg(long, env = "FREEPUSH_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// How long a client may take over its TLS handshake, s.
    #[arg(
        long,
        env = "FREEPUSH_TLS_HANDSHAKE_TIMEOUT_S",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    pub tls_handshake_timeout_s: f64,
    /// Tokens, one per line with an optional name after it (`<token>
    /// [name]`, `#` comments): every call but health must then send
    /// `authorization: Bearer <token>`. Re-read on SIGHUP.
    #[arg(long, env = "FREEPUSH_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// Serve a non-loopback address without authenticating clients (no
    /// --auth-token-file, no --tls-client-ca): anyone who can reach it may
    /// command robots. Refused without this flag.
    #[arg(long, env = "FREEPUSH_INSECURE")]
    pub insecure: bool,
}

/// What the options resolve to, the files read.
pub struct Security {
    /// TLS of the gRPC endpoint (ALPN h2).
    pub grpc_tls: Option<Arc<ServerConfig>>,
    /// TLS of the metrics endpoint (ALPN http/1.1), when it listens beyond
    /// loopback and TLS is on.
    pub metrics_tls: Option<Arc<ServerConfig>>,
    pub tokens: Option<Arc<TokenFile>>,
    pub handshake_timeout: Duration,
}

impl SecurityArgs {
    pub fn check(&self) -> Result<(), CliError> {
        let t = self.tls_handshake_timeout_s;
        if !(t.is_finite() && t > 0.0 && t <= 3600.0) {
            return Err(CliError::Input(format!(
                "--tls-handshake-timeout-s: must be in (0, 3600], got {t}"
            )));
        }
        Ok(())
    }

    fn authenticates(&self) -> bool {
        self.auth_token_file.is_some() || self.tls_client_ca.is_some()
    }

    /// Refuses to serve `listen` open when it is not a loopback address
    /// (see the module doc); warns of tokens in clear text.
    pub fn check_exposure(&self, listen: &str) -> Result<(), CliError> {
        if is_loopback(listen)? {
            return Ok(());
        }
        if !self.authenticates() && !self.insecure {
            let tls_alone = if self.tls_cert.is_some() {
                " (--tls-cert alone encrypts but lets anyone in)"
            } else {
                ""
            };
            return Err(CliError::Input(format!(
                "refusing to serve {listen}: it is not a loopback address and clients are not \
                 authenticated{tls_alone}, so anyone who can reach it could command robots. \
                 Give --auth-token-file FILE and/or TLS with client certificates \
                 (--tls-cert FILE --tls-key FILE --tls-client-ca FILE), or --insecure to \
                 serve it open on purpose"
            )));
        }
        if self.insecure && !self.authenticates() {
            tracing::warn!(
                address = listen,
                "--insecure: serving a non-loopback address to anyone who can reach it"
            );
        } else if self.auth_token_file.is_some() && self.tls_cert.is_none() {
            tracing::warn!(
                address = listen,
                "tokens without TLS: they cross the network in clear text (add --tls-cert and \
                 --tls-key unless the network encrypts)"
            );
        }
        Ok(())
    }

    /// Reads the certificates and the token file.
    pub fn load(&self, metrics_listen: Option<&str>) -> Result<Security, CliError> {
        let tokens = match &self.auth_token_file {
            None => None,
            Some(path) => Some(Arc::new(TokenFile::open(path).map_err(CliError::Input)?)),
        };
        let files = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(TlsFiles {
                cert,
                key,
                client_ca: self.tls_client_ca.as_deref(),
            }),
            _ => None,
        };
        let grpc_tls = match &files {
            None => None,
            Some(f) => Some(tls::server_config(f, tls::ALPN_H2).map_err(CliError::Input)?),
        };
        let metrics_tls = match (&files, metrics_listen) {
            (Some(f), Some(m)) if !is_loopback(m)? => {
                Some(tls::server_config(f, tls::ALPN_HTTP1).map_err(CliError::Input)?)
            }
            _ => None,
        };
        if files.is_none() {
            if let Some(m) = metrics_listen.filter(|m| !is_loopback(m).unwrap_or(false)) {
                tracing::info!(
                    address = m,
                    "the metrics endpoint is plain HTTP (aggregate figures, no session names)"
                );
            }
        }
        Ok(Security {
            grpc_tls,
            metrics_tls,
            tokens,
            handshake_timeout: Duration::from_secs_f64(self.tls_handshake_timeout_s),
        })
    }
}

/// Whether every address `listen` resolves to is a loopback one.
pub fn is_loopback(listen: &str) -> Result<bool, CliError> {
    let addrs: Vec<SocketAddr> = listen
        .to_socket_addrs()
        .map_err(|e| CliError::Input(format!("address `{listen}`: {e}")))?
        .collect();
    Ok(!addrs.is_empty() && addrs.iter().all(|a| a.ip().is_loopback()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct Flags {
        #[command(flatten)]
        security: SecurityArgs,
    }

    fn flags(args: &[&str]) -> SecurityArgs {
        <Flags as clap::Parser>::parse_from(std::iter::once("serve").chain(args.iter().copied()))
            .security
    }

    #[test]
    fn loopback_is_told_from_the_rest() {
        assert!(is_loopback("127.0.0.1:50051").unwrap());
        assert!(is_loopback("[::1]:0").unwrap());
        assert!(is_loopback("localhost:0").unwrap());
        assert!(!is_loopback("0.0.0.0:50051").unwrap());
        assert!(!is_loopback("[::]:50051").unwrap());
        assert!(!is_loopback("192.0.2.1:50051").unwrap());
        assert!(is_loopback("no port").is_err());
    }

    #[test]
    fn open_on_a_network_takes_authentication_or_insecure() {
        let open = flags(&[]);
        assert!(open.check_exposure("127.0.0.1:50051").is_ok());
        let e = open
            .check_exposure("0.0.0.0:50051")
            .unwrap_err()
            .to_string();
        for flag in [
            "--auth-token-file",
            "--tls-cert",
            "--tls-client-ca",
            "--insecure",
        ] {
            assert!(e.contains(flag), "{e}");
        }
        let tls_alone = flags(&["--tls-cert", "c", "--tls-key", "k"]);
        let e = tls_alone.check_exposure("0.0.0.0:50051").unwrap_err();
        assert!(e.to_string().contains("--tls-cert alone"), "{e}");
        let tokens = flags(&["--auth-token-file", "t"]);
        assert!(tokens.check_exposure("0.0.0.0:50051").is_ok());
        let mtls = flags(&["--tls-cert", "c", "--tls-key", "k", "--tls-client-ca", "ca"]);
        assert!(mtls.check_exposure("0.0.0.0:50051").is_ok());
        let insecure = flags(&["--insecure"]);
        assert!(insecure.check_exposure("0.0.0.0:50051").is_ok());
    }

    #[test]
    fn the_handshake_timeout_is_checked() {
        assert!(flags(&[]).check().is_ok());
        for bad in ["0", "-1", "NaN", "inf", "4000"] {
            let a = flags(&["--tls-handshake-timeout-s", bad]);
            assert!(a.check().is_err(), "{bad}");
        }
    }
}
