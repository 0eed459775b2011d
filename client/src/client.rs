//! Connecting to a `freepush-server`: [`connect`] with [`ConnectOptions`]
//! (connect timeout, retries with exponential backoff), and [`Client`],
//! the handle for the one-shot calls (`plan`, `simulate`, `stats`,
//! `health`) and for opening control [`Session`]s.
//!
//! A [`Client`] is cheap to clone: clones share one HTTP/2 connection
//! (tonic multiplexes every call and stream over it, and re-dials by
//! itself after the connection drops).

use std::time::Duration;

use freepush_proto::v1 as pb;
use pb::free_push_client::FreePushClient;
use tonic::transport::{Channel, Endpoint};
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
}

impl Default for ConnectOptions {
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(5),
            retries: 3,
            backoff: Duration::from_millis(200),
            max_decoding_bytes: 64 << 20,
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
/// parses as a URI.
pub fn normalize_address(address: &str) -> Result<String> {
    let address = address.trim();
    let full = if address.contains("://") {
        address.to_string()
    } else {
        format!("http://{address}")
    };
    let invalid = |reason: String| Error::InvalidAddress {
        address: address.to_string(),
        reason,
    };
    let uri: tonic::transport::Uri = full.parse().map_err(|e| invalid(format!("{e}")))?;
    match uri.scheme_str() {
        Some("http") => {}
        Some("https") => return Err(invalid("TLS is not supported; use http://".into())),
        _ => return Err(invalid("the scheme must be http".into())),
    }
    if uri.host().is_none_or(str::is_empty) {
        return Err(invalid("no host".into()));
    }
    Ok(full)
}

/// Connects to `address` (`http://host:port` or `host:port`), retrying
/// with backoff as `options` says.
pub async fn connect(address: &str, options: ConnectOptions) -> Result<Client> {
    let address = normalize_address(address)?;
    let endpoint = Endpoint::from_shared(address.clone())
        .map_err(|e| Error::InvalidAddress {
            address: address.clone(),
            reason: e.to_string(),
        })?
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

    /// The underlying channel, for other services on the same server.
    pub fn channel(&self) -> Channel {
        self.channel.clone()
    }

    /// The generated tonic client, for calls the wrappers don't cover
    /// (for example a control stream without a config, or hand-made messages).
    pub fn raw(&self) -> FreePushClient<Channel> {
        FreePushClient::new(self.channel.clone())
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
        assert!(normalize_address("https://x:1").is_err());
        assert!(normalize_address("ftp://x:1").is_err());
        assert!(normalize_address("not an address").is_err());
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
