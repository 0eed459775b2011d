//! Connecting to a `freepush-server`: [`connect`] with [`ConnectOptions`]
//! (connect timeout, retries with exponential backoff), and [`Client`],
//! the handle for the one-shot calls (`plan`, `simulate`, `stats`,
//! `health`) and for opening control [`Session`]s.
//!
//! A [`Client`] is cheap to clone: clones share one HTTP/2 connection
//! (tonic multiplexes every call and stream over it, and re-dials by
//! itself after the connection drops).
//!
//! A secured server takes TLS ([`TlsOptions`]: the CA to trust, a client
//! certificate for mutual TLS) and a bearer token ([`Token`]); both are
//! in the [`ConnectOptions`], so every call, stream and reconnect of the
//! client carries them.

use std::path::Path;
use std::time::Duration;

use freepush_proto::v1 as pb;
use pb::free_push_client::FreePushClient;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

use crate::session::Session;
use crate::{Error, Result};

/// The address the command line uses when none is given.
pub const DEFAULT_ADDRESS: &str = "http://127.0.0.1:50051";

/// How to reach the server.
#[derive(Debug, Clone, PartialEq)]
pub struct ConnectOptions {
    /// Limit on one connection attempt (TCP + HTTP/2 handshake), and on
    /// opening a control stream. Default 5 s.
    pub timeout: Duration,
    /// Further attempts after the first fails (also used when a session
    /// reconnects). Default 3.
    pub retries: u32,
    /// Wait before the first retry; doubled before each next one (capped
    /// at 5 s). Default 200 ms.
    pub backoff: Duration,
    /// Largest reply the client decodes, bytes. Default 64 MiB (replies
    /// with plans are larger than observations; the server's own limit
    /// applies to what it receives).
    pub max_decoding_bytes: usize,
    /// TLS to the server; `None`: plain text, unless the address is
    /// `https://` (then the system's roots are trusted). Default `None`.
    pub tls: Option<TlsOptions>,
    /// Sent as `authorization: Bearer <token>` with every call (health
    /// needs none). Default `None`.
    pub token: Option<Token>,
}

/// How to talk TLS to the server.
#[derive(Clone, Default, PartialEq, Eq)]
pub struct TlsOptions {
    /// The CA that signed the server's certificate (PEM); `None` trusts the
    /// system's roots.
    pub ca_pem: Option<Vec<u8>>,
    /// A client certificate chain and its key (PEM), for a server that asks
    /// for one (mutual TLS).
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// The name the server's certificate must carry, when it is not the
    /// address's host (for example an IP address's).
    pub domain: Option<String>,
}

impl TlsOptions {
    /// Reads the CA and the client certificate and key from files.
    pub fn from_files(ca: Option<&Path>, cert: Option<&Path>, key: Option<&Path>) -> Result<Self> {
        let read = |path: &Path, what: &str| {
            std::fs::read(path).map_err(|source| Error::Io {
                context: format!("reading the {what} {}", path.display()),
                source,
            })
        };
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some((read(c, "client certificate")?, read(k, "client key")?)),
            (None, None) => None,
            _ => {
                return Err(Error::Input(
                    "a client certificate needs its key, and a key its certificate".into(),
                ))
            }
        };
        Ok(Self {
            ca_pem: ca.map(|p| read(p, "CA certificate")).transpose()?,
            identity,
            domain: None,
        })
    }

    fn config(&self) -> ClientTlsConfig {
        let mut config = ClientTlsConfig::new();
        config = match &self.ca_pem {
            Some(ca) => config.ca_certificate(Certificate::from_pem(ca)),
            None => config.with_native_roots(),
        };
        if let Some((cert, key)) = &self.identity {
            config = config.identity(Identity::from_pem(cert, key));
        }
        if let Some(domain) = &self.domain {
            config = config.domain_name(domain.clone());
        }
        config
    }
}

impl std::fmt::Debug for TlsOptions {
    // Not the key.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsOptions")
            .field("ca_pem", &self.ca_pem.as_ref().map(|c| c.len()))
            .field("identity", &self.identity.is_some())
            .field("domain", &self.domain)
            .finish()
    }
}

/// A bearer token; its `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(MetadataValue<Ascii>);

impl Token {
    /// Checks that `token` can travel in a header (printable ASCII, no
    /// spaces); surrounding whitespace is trimmed.
    pub fn new(token: &str) -> Result<Self> {
        let token = token.trim();
        if token.is_empty() || !token.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(Error::Input(
                "a token is non-empty printable ASCII without spaces".into(),
            ));
        }
        let mut value: MetadataValue<Ascii> = format!("Bearer {token}")
            .parse()
            .map_err(|_| Error::Input("the token cannot travel in a header".into()))?;
        value.set_sensitive(true);
        Ok(Self(value))
    }

    /// The first line of `path` (a token file of the client's own).
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            context: format!("reading the token file {}", path.display()),
            source,
        })?;
        Self::new(text.lines().next().unwrap_or(""))
    }
}

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(..)")
    }
}

/// Adds the token, if any, to every call.
#[derive(Clone, Debug, Default)]
pub struct Bearer(Option<Token>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut request: tonic::Request<()>) -> tonic::Result<tonic::Request<()>> {
        if let Some(Token(value)) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// The client's channel with its token added to every call.
pub type AuthorizedChannel = InterceptedService<Channel, Bearer>;

impl Default for ConnectOptions {
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(5),
            retries: 3,
            backoff: Duration::from_millis(200),
            max_decoding_bytes: 64 << 20,
            tls: None,
            token: None,
        }
    }
}

impl ConnectOptions {
    /// The wait before retry number `attempt` (1-based).
    pub fn backoff_for(&self, attempt: u32) -> Duration {
        let factor = 1u32 << attempt.saturating_sub(1).min(16);
        (self.backoff * factor).min(Duration::from_secs(5))
    }
}

/// Adds `http://` to an address given without a scheme
/// (`127.0.0.1:50051` → `http://127.0.0.1:50051`) and checks that it
/// parses as a URI with scheme `http` or `https`.
pub fn normalize_address(address: &str) -> Result<String> {
    normalize_address_with(address, "http")
}

fn normalize_address_with(address: &str, scheme: &str) -> Result<String> {
    let address = address.trim();
    let full = if address.contains("://") {
        address.to_string()
    } else {
        format!("{scheme}://{address}")
    };
    let invalid = |reason: String| Error::InvalidAddress {
        address: address.to_string(),
        reason,
    };
    let uri: tonic::transport::Uri = full.parse().map_err(|e| invalid(format!("{e}")))?;
    match uri.scheme_str() {
        Some("http" | "https") => {}
        _ => return Err(invalid("the scheme must be http or https".into())),
    }
    if uri.host().is_none_or(str::is_empty) {
        return Err(invalid("no host".into()));
    }
    Ok(full)
}

/// Connects to `address` (`http://host:port`, `https://host:port` or
/// `host:port`, which is `https` when `options.tls` is set), retrying with
/// backoff as `options` says.
pub async fn connect(address: &str, options: ConnectOptions) -> Result<Client> {
    let address = normalize_address_with(
        address,
        if options.tls.is_some() {
            "https"
        } else {
            "http"
        },
    )?;
    let https = address.starts_with("https://");
    let invalid = |reason: String| Error::InvalidAddress {
        address: address.clone(),
        reason,
    };
    let mut endpoint =
        Endpoint::from_shared(address.clone()).map_err(|e| invalid(e.to_string()))?;
    match (&options.tls, https) {
        (Some(_), false) => {
            return Err(invalid(
                "TLS options were given for a plain-text http:// address: use https://".into(),
            ))
        }
        (tls, true) => {
            endpoint = endpoint
                .tls_config(tls.clone().unwrap_or_default().config())
                .map_err(|e| invalid(format!("TLS: {}", transport_reason(&e))))?;
        }
        (None, false) => {}
    }
    let endpoint = endpoint
        .connect_timeout(options.timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(20))
        .keep_alive_while_idle(false);
    let mut attempts = 0;
    loop {
        attempts += 1;
        let attempt = tokio::time::timeout(options.timeout, endpoint.connect()).await;
        let reason = match attempt {
            Ok(Ok(channel)) => {
                return Ok(Client {
                    channel,
                    bearer: Bearer(options.token.clone()),
                    address,
                    options,
                })
            }
            Ok(Err(e)) => transport_reason(&e),
            Err(_) => format!("timed out after {:?}", options.timeout),
        };
        if attempts > options.retries {
            return Err(Error::Connect {
                address,
                attempts,
                reason,
            });
        }
        tokio::time::sleep(options.backoff_for(attempts)).await;
    }
}

/// The innermost cause of a transport error ("connection refused" rather
/// than "transport error").
fn transport_reason(e: &tonic::transport::Error) -> String {
    let mut reason = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(s) = source {
        reason = s.to_string();
        source = s.source();
    }
    reason
}

/// A connection to a freepush server.
#[derive(Debug, Clone)]
pub struct Client {
    channel: Channel,
    bearer: Bearer,
    address: String,
    options: ConnectOptions,
}

impl Client {
    /// The normalized address (`http://host:port`).
    pub fn address(&self) -> &str {
        &self.address
    }

    pub fn options(&self) -> &ConnectOptions {
        &self.options
    }

    /// The underlying channel, without the token (enough for health).
    pub fn channel(&self) -> Channel {
        self.channel.clone()
    }

    /// The channel with the token added to every call, for other services
    /// on the same server (reflection).
    pub fn authorized_channel(&self) -> AuthorizedChannel {
        InterceptedService::new(self.channel.clone(), self.bearer.clone())
    }

    /// The generated tonic client, for calls the wrappers don't cover
    /// (for example a control stream without a config, or hand-made messages).
    pub fn raw(&self) -> FreePushClient<AuthorizedChannel> {
        FreePushClient::new(self.authorized_channel())
            .max_decoding_message_size(self.options.max_decoding_bytes)
            .max_encoding_message_size(usize::MAX)
    }

    /// One cold-started solve (`Plan`).
    pub async fn plan(&self, request: pb::PlanRequest) -> Result<pb::PlanReply> {
        Ok(self.raw().plan(request).await?.into_inner())
    }

    /// Convenience: plan from `state` (9 values) to `goal` with `config`.
    pub async fn plan_from(
        &self,
        config: pb::Config,
        state: &[f64],
        goal: pb::Goal,
    ) -> Result<pb::PlanReply> {
        self.plan(pb::PlanRequest {
            config: Some(config),
            state: Some(pb::State {
                values: state.to_vec(),
            }),
            goal: Some(goal),
        })
        .await
    }

    /// The model rolled forward (`Simulate`).
    pub async fn simulate(&self, request: pb::SimulateRequest) -> Result<pb::SimulateReply> {
        Ok(self.raw().simulate(request).await?.into_inner())
    }

    /// Server and per-session statistics (`GetStats`).
    pub async fn stats(&self) -> Result<pb::StatsReply> {
        Ok(self
            .raw()
            .get_stats(pb::StatsRequest {})
            .await?
            .into_inner())
    }

    /// `grpc.health.v1.Health/Check` for `service` (`""` is the whole server).
    pub async fn health(&self, service: &str) -> Result<ServingStatus> {
        let reply = HealthClient::new(self.channel.clone())
            .check(HealthCheckRequest {
                service: service.to_string(),
            })
            .await?
            .into_inner();
        Ok(ServingStatus::try_from(reply.status).unwrap_or(ServingStatus::Unknown))
    }

    /// Opens a control stream and sends `config` as its first message.
    /// See [`Session`] for the reconnect behaviour.
    pub async fn session(&self, config: pb::SessionConfig) -> Result<Session> {
        Session::open(self.clone(), config).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_without_scheme_get_http() {
        assert_eq!(
            normalize_address("127.0.0.1:50051").unwrap(),
            "http://127.0.0.1:50051"
        );
        assert_eq!(
            normalize_address("http://localhost:1").unwrap(),
            "http://localhost:1"
        );
        assert_eq!(normalize_address("https://x:1").unwrap(), "https://x:1");
        assert_eq!(
            normalize_address_with("x:1", "https").unwrap(),
            "https://x:1"
        );
        assert!(normalize_address("ftp://x:1").is_err());
        assert!(normalize_address("not an address").is_err());
    }

    #[test]
    fn tokens_are_checked_and_never_shown() {
        let t = Token::new("  s3cret-token-value \n").unwrap();
        assert_eq!(format!("{t:?}"), "Token(..)");
        let options = ConnectOptions {
            token: Some(t),
            ..Default::default()
        };
        assert!(!format!("{options:?}").contains("s3cret"));
        assert!(Token::new("").is_err());
        assert!(Token::new("two words").is_err());
        assert!(Token::new("tökén").is_err());
    }

    #[tokio::test]
    async fn tls_options_need_an_https_address() {
        let options = ConnectOptions {
            tls: Some(TlsOptions::default()),
            ..Default::default()
        };
        match connect("http://127.0.0.1:1", options).await.unwrap_err() {
            Error::InvalidAddress { reason, .. } => assert!(reason.contains("https"), "{reason}"),
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn backoff_doubles_and_is_capped() {
        let o = ConnectOptions::default();
        assert_eq!(o.backoff_for(1), Duration::from_millis(200));
        assert_eq!(o.backoff_for(2), Duration::from_millis(400));
        assert_eq!(o.backoff_for(3), Duration::from_millis(800));
        assert_eq!(o.backoff_for(30), Duration::from_secs(5));
    }

    #[tokio::test]
    async fn connect_fails_with_the_reason_after_retries() {
        // Port 1 on loopback: nothing listens there.
        let options = ConnectOptions {
            timeout: Duration::from_millis(500),
            retries: 1,
            backoff: Duration::from_millis(10),
            ..Default::default()
        };
        let err = connect("127.0.0.1:1", options).await.unwrap_err();
        match &err {
            Error::Connect { attempts, .. } => assert_eq!(*attempts, 2),
            other => panic!("unexpected {other:?}"),
        }
        assert!(err.is_transport());
    }
}
