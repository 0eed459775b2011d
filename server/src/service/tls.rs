//! TLS on the server's endpoints (`serve --tls-cert --tls-key`, mutual
//! TLS with `--tls-client-ca`), with rustls (ring).
//!
//! The server does its own handshakes instead of leaving them to tonic so
//! that a refused one (a plain-text client, a client certificate from
//! another CA, a handshake that never ends) is logged with the peer's
//! address and the reason, and so that the metrics endpoint can share the
//! same certificate. Handshakes run concurrently, each within the
//! handshake timeout; a connection reaches the gRPC or HTTP server only
//! once its handshake succeeded.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::server::WebPkiClientVerifier;
use tokio_rustls::rustls::{self, RootCertStore, ServerConfig};
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;

/// ALPN of gRPC (HTTP/2) and of the metrics endpoint (HTTP/1.1).
pub const ALPN_H2: &[u8] = b"h2";
pub const ALPN_HTTP1: &[u8] = b"http/1.1";

/// Connections whose handshake is done but which the server has not yet
/// taken; past this, finished handshakes wait.
const ACCEPTED_BACKLOG: usize = 64;

/// Wait after a failed `accept` (out of file descriptors, say) before the
/// next, so that the loop does not spin.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(50);

/// The server's certificate and key, and the CA its clients' certificates
/// must be signed by (mutual TLS) if any, as files.
#[derive(Debug, Clone)]
pub struct TlsFiles<'a> {
    pub cert: &'a Path,
    pub key: &'a Path,
    pub client_ca: Option<&'a Path>,
}

fn certificates(path: &Path, what: &str) -> Result<Vec<CertificateDer<'static>>, String> {
    let certs = CertificateDer::pem_file_iter(path)
        .and_then(|i| i.collect::<Result<Vec<_>, _>>())
        .map_err(|e| format!("{what} {}: {e}", path.display()))?;
    if certs.is_empty() {
        return Err(format!(
            "{what} {}: no PEM certificate in it",
            path.display()
        ));
    }
    Ok(certs)
}

/// A rustls server configuration from `files`, offering `alpn`.
pub fn server_config(files: &TlsFiles<'_>, alpn: &[u8]) -> Result<Arc<ServerConfig>, String> {
    // rustls 0.23.48 deprecates ring's provider for lacking post-quantum
    // key exchange; it is the one tonic's `tls-ring` uses (aws-lc-rs, which
    // has it, needs a C toolchain build of its own).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let chain = certificates(files.cert, "--tls-cert")?;
    let key = PrivateKeyDer::from_pem_file(files.key)
        .map_err(|e| format!("--tls-key {}: {e}", files.key.display()))?;
    let builder = ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?;
    let builder = match files.client_ca {
        None => builder.with_no_client_auth(),
        Some(ca) => {
            let mut roots = RootCertStore::empty();
            for cert in certificates(ca, "--tls-client-ca")? {
                roots
                    .add(cert)
                    .map_err(|e| format!("--tls-client-ca {}: {e}", ca.display()))?;
            }
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .map_err(|e| format!("--tls-client-ca {}: {e}", ca.display()))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    let mut config = builder.with_single_cert(chain, key).map_err(|e| {
        format!(
            "--tls-cert {} with --tls-key {}: {e}",
            files.cert.display(),
            files.key.display()
        )
    })?;
    config.alpn_protocols = vec![alpn.to_vec()];
    Ok(Arc::new(config))
}

/// A handshaken connection and its peer.
pub type Accepted = (TlsStream<TcpStream>, SocketAddr);

/// Accepts on `listener` and handshakes each connection with `config`
/// (within `handshake_timeout`), yielding the ones that succeed. A failed
/// handshake is logged with the peer and `endpoint`. Ends when the
/// receiver is dropped.
pub fn accept(
    listener: TcpListener,
    config: Arc<ServerConfig>,
    handshake_timeout: Duration,
    endpoint: &'static str,
) -> mpsc::Receiver<Accepted> {
    let (tx, rx) = mpsc::channel(ACCEPTED_BACKLOG);
    let acceptor = TlsAcceptor::from(config);
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = tokio::select! {
                r = listener.accept() => match r {
                    Ok(c) => c,
                    Err(e) => {
                        tracing::debug!(endpoint, error = %e, "accept failed");
                        tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                        continue;
                    }
                },
                _ = tx.closed() => return,
            };
            let _ = tcp.set_nodelay(true);
            let acceptor = acceptor.clone();
            let tx = tx.clone();
            tokio::spawn(async move {
                match tokio::time::timeout(handshake_timeout, acceptor.accept(tcp)).await {
                    Ok(Ok(tls)) => {
                        let _ = tx.send((tls, peer)).await;
                    }
                    Ok(Err(e)) => tracing::warn!(
                        %peer,
                        endpoint,
                        error = %e,
                        "refused a connection: TLS handshake failed"
                    ),
                    Err(_) => tracing::warn!(
                        %peer,
                        endpoint,
                        timeout_s = handshake_timeout.as_secs_f64(),
                        "refused a connection: no TLS handshake within the timeout"
                    ),
                }
            });
        }
    });
    rx
}

/// The handshaken connections as an axum listener (the metrics endpoint).
pub struct Listener {
    pub accepted: mpsc::Receiver<Accepted>,
    pub local: SocketAddr,
}

impl axum::serve::Listener for Listener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.accepted.recv().await {
            Some(c) => c,
            // The accept loop only ends when this receiver is dropped.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}
