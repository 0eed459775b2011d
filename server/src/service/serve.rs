//! The `freepush-server serve` process around the service: its options,
//! logging, the runtime, binding, the worker pool, health and reflection,
//! the metrics endpoint, and on SIGINT/SIGTERM the drain and shutdown.
//!
//! Drain: new Control streams are refused and health turns NOT_SERVING; the
//! open streams may go on for `--drain-timeout-s` (a second signal cuts that
//! short), then they are ended with UNAVAILABLE. Then the gRPC and metrics
//! servers stop and the workers are shut down.
//!
//! Who may connect (TLS, tokens, the refusal to serve a network open by
//! accident) is [`super::security`]'s; SIGHUP re-reads the token file.

use std::io::Write;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use tonic::service::interceptor::InterceptedService;

use super::auth::{Authenticate, TokenFile};
use super::convert::ProtoDefaults;
use super::pool::Pool;
use super::security::{Security, SecurityArgs};
use super::stats::Stats;
use super::{grpc_service, metrics, tls, Shared, SERVICE_NAME};
use crate::error::CliError;

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

impl LogFormat {
    fn name(self) -> &'static str {
        match self {
            LogFormat::Text => "text",
            LogFormat::Json => "json",
        }
    }
}

/// Options of `freepush-server serve`; each has an environment variable.
#[derive(clap::Parser, Debug, Clone)]
#[command(name = "freepush-server serve")]
pub struct ServeArgs {
    /// Address of the gRPC endpoint (port 0 picks a free one; the bound
    /// address is printed on stdout).
    #[arg(long, env = "FREEPUSH_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Address of the Prometheus endpoint (`GET /metrics`); off when unset.
    #[arg(long, env = "FREEPUSH_METRICS_LISTEN")]
    pub metrics_listen: Option<String>,
    /// Solver worker processes [default: the number of available cores].
    #[arg(long, env = "FREEPUSH_WORKERS", value_parser = clap::value_parser!(u16).range(1..=256))]
    pub workers: Option<u16>,
    /// Most Control streams open at once; more are refused with RESOURCE_EXHAUSTED.
    #[arg(long, env = "FREEPUSH_MAX_SESSIONS", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_sessions: u32,
    /// Largest gRPC message accepted or sent, bytes.
    #[arg(long, env = "FREEPUSH_MAX_MESSAGE_BYTES", default_value_t = 1 << 20, value_parser = clap::value_parser!(u32).range(1024..))]
    pub max_message_bytes: u32,
    /// Admission control: the share of each solver worker's time the
    /// sessions pinned to it may take, by their measured demand (step rate
    /// times mean step time) and a new session's prior; a Control stream
    /// that would push its worker past it is refused with
    /// RESOURCE_EXHAUSTED. In (0, 1].
    #[arg(long, env = "FREEPUSH_TARGET_UTILISATION", default_value_t = super::capacity::DEFAULT_TARGET_UTILISATION)]
    pub target_utilisation: f64,
    /// Solve deadline when a client's config leaves mpc.deadline_ms unset, ms.
    #[arg(long, env = "FREEPUSH_DEFAULT_DEADLINE_MS", default_value_t = 50.0)]
    pub default_deadline_ms: f64,
    /// On SIGINT/SIGTERM, how long open Control streams may go on, s.
    #[arg(long, env = "FREEPUSH_DRAIN_TIMEOUT_S", default_value_t = 10.0)]
    pub drain_timeout_s: f64,
    /// Log filter (`info`, `debug`, `freepush_server=debug,warn`, …).
    #[arg(long, env = "FREEPUSH_LOG", default_value = "info")]
    pub log_level: String,
    /// Log line format on stderr.
    #[arg(long, env = "FREEPUSH_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Do not seed each worker's cold-start templates for the default
    /// configuration at start-up (1–2 s of solves per worker on an idle
    /// 2-core machine, before the server answers; a session's first step
    /// from rest then starts from a rollout until a cold start of its own
    /// configuration has converged).
    #[arg(long, env = "FREEPUSH_NO_SEED_TEMPLATES")]
    pub no_seed_templates: bool,
    #[command(flatten)]
    pub security: SecurityArgs,
}

impl ServeArgs {
    /// The options from the environment alone (no subcommand given).
    pub fn from_env() -> Self {
        <Self as clap::Parser>::parse_from(["freepush-server serve"])
    }

    fn check(&self) -> Result<(), CliError> {
        if !(self.default_deadline_ms.is_finite() && self.default_deadline_ms > 0.0) {
            return Err(CliError::Input(format!(
                "--default-deadline-ms: must be finite and > 0, got {}",
                self.default_deadline_ms
            )));
        }
        if !(self.target_utilisation > 0.0 && self.target_utilisation <= 1.0) {
            return Err(CliError::Input(format!(
                "--target-utilisation: must be in (0, 1], got {}",
                self.target_utilisation
            )));
        }
        if !(self.drain_timeout_s.is_finite() && self.drain_timeout_s >= 0.0) {
            return Err(CliError::Input(format!(
                "--drain-timeout-s: must be finite and >= 0, got {}",
                self.drain_timeout_s
            )));
        }
        self.security.check()
    }

    /// `--drain-timeout-s` (checked finite and >= 0); too long for a
    /// `Duration` means forever.
    fn drain_timeout(&self) -> Duration {
        Duration::try_from_secs_f64(self.drain_timeout_s).unwrap_or(Duration::MAX)
    }
}

fn env_filter(level: &str) -> Result<tracing_subscriber::EnvFilter, String> {
    tracing_subscriber::EnvFilter::try_new(level).map_err(|e| format!("log level `{level}`: {e}"))
}

fn init_logging(level: &str, format: LogFormat) -> Result<(), CliError> {
    let filter = env_filter(level).map_err(CliError::Input)?;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let result = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
    // Already initialised (tests): keep the first.
    let _ = result;
    Ok(())
}

/// Logging of a worker process, as its front told it through the env
/// (see [`worker_env`]).
pub(super) fn init_logging_from_env() {
    let level = std::env::var("FREEPUSH_LOG").unwrap_or_else(|_| "info".into());
    let format = match std::env::var("FREEPUSH_LOG_FORMAT").as_deref() {
        Ok("json") => LogFormat::Json,
        _ => LogFormat::Text,
    };
    if env_filter(&level).is_err() {
        let _ = init_logging("info", format);
    } else {
        let _ = init_logging(&level, format);
    }
}

/// The environment that makes the workers log like the front.
fn worker_env(args: &ServeArgs) -> Vec<(String, String)> {
    vec![
        ("FREEPUSH_LOG".to_string(), args.log_level.clone()),
        (
            "FREEPUSH_LOG_FORMAT".to_string(),
            args.log_format.name().to_string(),
        ),
        (
            super::worker::WORKER_SEED_ENV.to_string(),
            if args.no_seed_templates { "0" } else { "1" }.to_string(),
        ),
    ]
}

/// `freepush-server serve`.
pub fn serve(args: ServeArgs) -> Result<(), CliError> {
    args.check()?;
    init_logging(&args.log_level, args.log_format)?;
    args.security.check_exposure(&args.listen)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("freepush-front")
        .build()
        .map_err(|e| CliError::Runtime(format!("starting the runtime: {e}")))?;
    let result = runtime.block_on(run(args));
    runtime.shutdown_timeout(Duration::from_secs(1));
    result
}

fn runtime_error(what: &str, e: &dyn std::fmt::Display) -> CliError {
    CliError::Runtime(format!("{what}: {e}"))
}

async fn wait_for_signal() -> &'static str {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
                return "SIGINT";
            }
        };
        tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = tokio::signal::ctrl_c() => "SIGINT",
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        "SIGINT"
    }
}

/// Resolves once `stop` is set: the servers' shutdown signal.
async fn stopped(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

async fn run(args: ServeArgs) -> Result<(), CliError> {
    let metrics_listen = args.metrics_listen.as_deref().filter(|a| !a.is_empty());
    let security = args.security.load(metrics_listen)?;
    // From here on (well before the listening line) a SIGHUP reloads.
    if let Some(tokens) = &security.tokens {
        reload_on_sighup(tokens.clone())?;
    }
    let listener = TcpListener::bind(&args.listen)
        .await
        .map_err(|e| runtime_error(&format!("binding {}", args.listen), &e))?;
    let addr = listener
        .local_addr()
        .map_err(|e| runtime_error("reading the bound address", &e))?;
    let metrics_listener = match metrics_listen {
        None => None,
        Some(a) => Some(
            TcpListener::bind(a)
                .await
                .map_err(|e| runtime_error(&format!("binding the metrics address {a}"), &e))?,
        ),
    };

    let workers = match args.workers {
        Some(n) => usize::from(n),
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let stats = Arc::new(Stats::new());
    let pool = Pool::start(
        workers,
        worker_env(&args),
        stats.clone(),
        args.target_utilisation,
    )
    .await
    .map_err(CliError::Runtime)?;
    // Admission prices the first sessions by this machine's measured step
    // cost, not by a fixed guess.
    super::calibrate::calibrate(&pool).await;
    let shared = Arc::new(Shared::new(
        pool.clone(),
        stats,
        ProtoDefaults {
            deadline_ms: args.default_deadline_ms,
        },
        args.max_sessions as usize,
    ));

    let (stop_tx, stop_rx) = watch::channel(false);
    let (health, mut server) = start_grpc(
        listener,
        &shared,
        &security,
        args.max_message_bytes as usize,
        stop_rx.clone(),
    )
    .await?;
    let metrics = metrics_listener.map(|l| start_metrics(l, &shared, &security, stop_rx));

    tracing::info!(
        address = %addr,
        workers,
        worker_pids = ?pool.pids(),
        max_sessions = args.max_sessions,
        target_utilisation = args.target_utilisation,
        default_deadline_ms = args.default_deadline_ms,
        tls = security.grpc_tls.is_some(),
        client_certificates = args.security.tls_client_ca.is_some(),
        tokens = security.tokens.as_ref().map_or(0, |t| t.tokens().len()),
        "freepush-server ready"
    );
    {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "freepush-server listening on {addr}");
        let _ = out.flush();
    }

    let signal = tokio::select! {
        s = wait_for_signal() => s,
        r = &mut server => {
            pool.shutdown(Duration::from_secs(2)).await;
            return match r {
                Ok(Ok(())) => Ok(()),
                Ok(Err(e)) => Err(runtime_error("the gRPC server failed", &e)),
                Err(e) => Err(runtime_error("the gRPC server failed", &e)),
            };
        }
    };

    drain(&shared, &health, signal, &args).await;

    // Stop accepting and close the connections (GOAWAY); give in-flight
    // unary calls, health watches and metrics scrapes a moment.
    stop_tx.send_replace(true);
    let grace = tokio::time::Instant::now() + Duration::from_secs(1);
    if tokio::time::timeout_at(grace, &mut server).await.is_err() {
        server.abort();
    }
    if let Some(mut m) = metrics {
        match tokio::time::timeout_at(grace, &mut m).await {
            Err(_) => m.abort(),
            Ok(Ok(Err(e))) => tracing::warn!(error = %e, "the metrics endpoint failed"),
            Ok(_) => {}
        }
    }
    pool.shutdown(Duration::from_secs(2)).await;
    let t = shared.stats.transport_summary();
    tracing::info!(
        worker_round_trips = t.count,
        transport_p50_us = t.p50_ms * 1e3,
        transport_p99_us = t.p99_ms * 1e3,
        transport_max_us = t.max_ms * 1e3,
        "freepush-server stopped"
    );
    Ok(())
}

type Health = tonic_health::server::HealthReporter;
type ServerTask = JoinHandle<Result<(), tonic::transport::Error>>;

/// Re-reads the token file at each SIGHUP; a file that cannot be read or
/// is invalid leaves the previous tokens in force. Open sessions go on.
fn reload_on_sighup(tokens: Arc<TokenFile>) -> Result<(), CliError> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut hangup = signal(SignalKind::hangup())
            .map_err(|e| runtime_error("installing the SIGHUP handler", &e))?;
        tokio::spawn(async move {
            while hangup.recv().await.is_some() {
                match tokens.reload() {
                    Ok(n) => tracing::info!(
                        file = %tokens.path().display(),
                        tokens = n,
                        "SIGHUP: reloaded the token file"
                    ),
                    Err(e) => tracing::error!(
                        error = %e,
                        "SIGHUP: the token file was not reloaded; the previous tokens stay"
                    ),
                }
            }
        });
    }
    #[cfg(not(unix))]
    let _ = tokens;
    Ok(())
}

/// Serves FreePush, health and reflection on `listener` until `stop`, over
/// TLS if `security` says so; every service but health behind the token
/// check when there are tokens.
async fn start_grpc(
    listener: TcpListener,
    shared: &Arc<Shared>,
    security: &Security,
    max_message_bytes: usize,
    stop: watch::Receiver<bool>,
) -> Result<(Health, ServerTask), CliError> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::Serving)
        .await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(freepush_proto::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection()
        .build_v1()
        .map_err(|e| runtime_error("building reflection", &e))?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .map_err(|e| runtime_error("building reflection", &e))?;

    let freepush = grpc_service(shared.clone(), max_message_bytes);
    // Small stream windows keep a flooding stream's unread frames within
    // h2's per-connection budget (see `session::STREAM_WINDOW_BYTES`).
    let mut builder = tonic::transport::Server::builder()
        .initial_stream_window_size(super::session::STREAM_WINDOW_BYTES)
        .initial_connection_window_size(super::session::CONNECTION_WINDOW_BYTES);
    let router = builder.add_service(health_service);
    let router = match &security.tokens {
        None => router
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(freepush),
        Some(tokens) => {
            let auth = Authenticate(tokens.clone());
            router
                .add_service(InterceptedService::new(reflection_v1, auth.clone()))
                .add_service(InterceptedService::new(reflection_v1alpha, auth.clone()))
                .add_service(InterceptedService::new(freepush, auth))
        }
    };
    let task = match &security.grpc_tls {
        None => {
            let incoming =
                tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
            tokio::spawn(router.serve_with_incoming_shutdown(incoming, stopped(stop)))
        }
        Some(config) => {
            let accepted =
                tls::accept(listener, config.clone(), security.handshake_timeout, "grpc");
            let incoming = ReceiverStream::new(accepted).map(|(io, _)| Ok::<_, std::io::Error>(io));
            tokio::spawn(router.serve_with_incoming_shutdown(incoming, stopped(stop)))
        }
    };
    Ok((health, task))
}

/// Serves `GET /metrics` on `listener` until `stop`.
/// Over TLS when `security` has a configuration for it.
fn start_metrics(
    listener: TcpListener,
    shared: &Arc<Shared>,
    security: &Security,
    stop: watch::Receiver<bool>,
) -> JoinHandle<std::io::Result<()>> {
    let addr: Option<SocketAddr> = listener.local_addr().ok();
    let tls = security.metrics_tls.is_some();
    tracing::info!(address = ?addr, tls, "Prometheus metrics on /metrics");
    let shared = shared.clone();
    let render = move || shared.prometheus();
    match (&security.metrics_tls, addr) {
        (Some(config), Some(local)) => {
            let accepted = tls::accept(
                listener,
                config.clone(),
                security.handshake_timeout,
                "metrics",
            );
            tokio::spawn(metrics::serve(
                tls::Listener { accepted, local },
                render,
                stopped(stop),
            ))
        }
        _ => tokio::spawn(metrics::serve(listener, render, stopped(stop))),
    }
}

/// Refuses new sessions, reports NOT_SERVING and lets the open streams end:
/// by themselves within the drain timeout, else (or at a second signal)
/// with UNAVAILABLE, waiting at most a second more for them.
async fn drain(shared: &Shared, health: &Health, signal: &'static str, args: &ServeArgs) {
    tracing::info!(
        signal,
        open_sessions = shared.open_streams(),
        drain_timeout_s = args.drain_timeout_s,
        "draining"
    );
    shared.start_draining();
    health
        .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::NotServing)
        .await;
    health
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    let drained = tokio::select! {
        done = tokio::time::timeout(args.drain_timeout(), shared.streams_closed()) => done.is_ok(),
        s = wait_for_signal() => {
            tracing::warn!(signal = s, "second signal: not waiting for open sessions");
            false
        }
    };
    if !drained {
        tracing::warn!(
            open_sessions = shared.open_streams(),
            "ending the open sessions"
        );
        shared.abort_sessions();
        let _ = tokio::time::timeout(Duration::from_secs(1), shared.streams_closed()).await;
    }
}
