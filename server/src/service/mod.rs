//! The gRPC service `freepush.v1.FreePush` (`freepush-server serve`).
//!
//! The front process (tokio + tonic) checks every request
//! ([`convert`]), keeps the sessions' observation slots and statistics, and
//! sends the solver work to N worker processes ([`pool`], [`worker`]) over a
//! small framed protocol ([`protocol`]): Ipopt/MUMPS serialise solves within
//! a process, so parallelism needs processes. Each Control stream's
//! controller lives on one worker, pinned there when the stream is
//! configured. Health (`grpc.health.v1`) and reflection (v1 and v1alpha) are
//! served beside it, and Prometheus text on `--metrics-listen`.

pub mod convert;
mod metrics_http;
mod pool;
pub mod protocol;
mod session;
mod stats;
mod worker;

use std::io::Write;
use std::pin::Pin as StdPin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use freepush_proto::v1 as pb;
use freepush_proto::v1::free_push_server::{FreePush, FreePushServer};
use tokio::sync::{mpsc, watch, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::cli::{CliError, SIMULATE_TOLERANCE};
use convert::{Defaults, PlanInput, SimulateInput};
use pool::Pool;
use protocol::{request, response};
use stats::{Stats, StepRecord};

pub use worker::worker_main;

/// The full name of the service, as health and reflection know it.
pub const SERVICE_NAME: &str = "freepush.v1.FreePush";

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
        if !(self.drain_timeout_s.is_finite() && self.drain_timeout_s >= 0.0) {
            return Err(CliError::Input(format!(
                "--drain-timeout-s: must be finite and >= 0, got {}",
                self.drain_timeout_s
            )));
        }
        Ok(())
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

/// Logging of a worker process, as its front told it through the env.
fn init_logging_from_env() {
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

/// State shared by the service, the sessions and the metrics endpoint.
pub(crate) struct Shared {
    pool: Arc<Pool>,
    stats: Arc<Stats>,
    defaults: Defaults,
    max_sessions: usize,
    active_streams: AtomicUsize,
    draining: AtomicBool,
    /// Set when the drain timeout passes: open sessions end with UNAVAILABLE.
    abort_sessions: watch::Sender<bool>,
    /// Simulate calls running at once (they run on blocking threads here).
    simulate_slots: Semaphore,
}

struct FreePushService(Arc<Shared>);

type ControlStream =
    StdPin<Box<dyn tokio_stream::Stream<Item = Result<pb::ControlReply, Status>> + Send>>;

#[tonic::async_trait]
impl FreePush for FreePushService {
    type ControlStream = ControlStream;

    async fn control(
        &self,
        request: Request<Streaming<pb::ControlRequest>>,
    ) -> Result<Response<Self::ControlStream>, Status> {
        let ctx = &self.0;
        if ctx.draining.load(Ordering::SeqCst) {
            return Err(Status::unavailable(
                "the server is shutting down and takes no new sessions",
            ));
        }
        let open = ctx.active_streams.fetch_add(1, Ordering::SeqCst);
        let permit = session::SessionPermit(ctx.clone());
        if open >= ctx.max_sessions {
            ctx.stats.session_rejected();
            return Err(Status::resource_exhausted(format!(
                "too many sessions: at most {} Control streams may be open at once",
                ctx.max_sessions
            )));
        }
        let (tx, rx) = mpsc::channel(2);
        tokio::spawn(session::run(ctx.clone(), request.into_inner(), tx, permit));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanReply>, Status> {
        let ctx = &self.0;
        let received = Instant::now();
        let input = PlanInput::from_proto(request.get_ref(), &ctx.defaults)?;
        ctx.stats.plan_call();
        let sent = Instant::now();
        let body = ctx
            .pool
            .call_any(request::Body::Plan(protocol::PlanCall {
                config: Some(convert::config_to_proto(&input.config)),
                state: input.state.to_vec(),
                goal: input.goal.0.to_vec(),
            }))
            .await?;
        let round_trip = sent.elapsed();
        let response::Body::Stepped(r) = body else {
            return Err(Status::internal(format!(
                "unexpected worker answer to a plan: {body:?}"
            )));
        };
        ctx.stats
            .transport(round_trip.saturating_sub(Duration::from_nanos(r.handle_time_ns)));
        ctx.stats.step(
            None,
            &StepRecord {
                failed: r.source != pb::CommandSource::Plan as i32,
                deadline_missed: r.deadline_missed,
                solve_time: Duration::from_nanos(r.solve_time_ns),
                server_time: received.elapsed(),
            },
        );
        Ok(Response::new(pb::PlanReply {
            v: r.v,
            omega: r.omega,
            status: r.status,
            iterations: r.iterations,
            solve_time_us: r.solve_time_ns / 1000,
            cost: r.cost,
            plan: r.plan,
        }))
    }

    async fn simulate(
        &self,
        request: Request<pb::SimulateRequest>,
    ) -> Result<Response<pb::SimulateReply>, Status> {
        let ctx = &self.0;
        let input = SimulateInput::from_proto(request.get_ref(), &ctx.defaults)?;
        ctx.stats.simulate_call();
        let _slot = ctx
            .simulate_slots
            .acquire()
            .await
            .map_err(|_| Status::unavailable("the server is shutting down"))?;
        // Exactly `freepush-server simulate`: the adaptive integrator per control.
        let states = tokio::task::spawn_blocking(move || {
            let model = input.config.model();
            let mut x = input.x0;
            input
                .controls
                .iter()
                .map(|u| {
                    x = model.integrate(&x, u, input.dt, SIMULATE_TOLERANCE);
                    convert::state_msg(&x)
                })
                .collect::<Vec<_>>()
        })
        .await
        .map_err(|e| {
            let what = if e.is_panic() {
                worker::panic_message(&e.into_panic())
            } else {
                e.to_string()
            };
            Status::internal(format!("simulation failed: {what}"))
        })?;
        Ok(Response::new(pb::SimulateReply { states }))
    }

    async fn get_stats(
        &self,
        _request: Request<pb::StatsRequest>,
    ) -> Result<Response<pb::StatsReply>, Status> {
        Ok(Response::new(self.0.stats.reply()))
    }
}

/// `freepush-server serve`.
pub fn serve(args: ServeArgs) -> Result<(), CliError> {
    args.check()?;
    init_logging(&args.log_level, args.log_format)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("freepush-front")
        .build()
        .map_err(|e| CliError::Runtime(format!("starting the runtime: {e}")))?;
    let result = runtime.block_on(run(args));
    runtime.shutdown_timeout(Duration::from_secs(1));
    result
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

async fn run(args: ServeArgs) -> Result<(), CliError> {
    let rt = |what: &str, e: &dyn std::fmt::Display| CliError::Runtime(format!("{what}: {e}"));
    let listener = tokio::net::TcpListener::bind(&args.listen)
        .await
        .map_err(|e| rt(&format!("binding {}", args.listen), &e))?;
    let addr = listener
        .local_addr()
        .map_err(|e| rt("reading the bound address", &e))?;
    let metrics_listener = match args.metrics_listen.as_deref().filter(|a| !a.is_empty()) {
        None => None,
        Some(a) => Some(
            tokio::net::TcpListener::bind(a)
                .await
                .map_err(|e| rt(&format!("binding the metrics address {a}"), &e))?,
        ),
    };

    let workers = match args.workers {
        Some(n) => usize::from(n),
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let stats = Arc::new(Stats::new());
    let log_env = vec![
        ("FREEPUSH_LOG".to_string(), args.log_level.clone()),
        (
            "FREEPUSH_LOG_FORMAT".to_string(),
            args.log_format.name().to_string(),
        ),
    ];
    let pool = Pool::start(workers, log_env, stats.clone())
        .await
        .map_err(CliError::Runtime)?;
    let shared = Arc::new(Shared {
        pool: pool.clone(),
        stats,
        defaults: Defaults {
            deadline_ms: args.default_deadline_ms,
        },
        max_sessions: args.max_sessions as usize,
        active_streams: AtomicUsize::new(0),
        draining: AtomicBool::new(false),
        abort_sessions: watch::channel(false).0,
        simulate_slots: Semaphore::new(workers.max(1)),
    });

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
        .map_err(|e| rt("building reflection", &e))?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .map_err(|e| rt("building reflection", &e))?;
    let max = args.max_message_bytes as usize;
    let service = FreePushServer::new(FreePushService(shared.clone()))
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let server = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(service)
        .serve_with_incoming_shutdown(incoming, async {
            let _ = stop_rx.await;
        });
    let mut server = tokio::spawn(server);

    let metrics = metrics_listener.map(|l| {
        let addr = l.local_addr().ok();
        tracing::info!(address = ?addr, "Prometheus metrics on /metrics");
        tokio::spawn(metrics_http::serve(l, shared.clone()))
    });

    tracing::info!(
        address = %addr,
        workers,
        worker_pids = ?pool.pids(),
        max_sessions = args.max_sessions,
        default_deadline_ms = args.default_deadline_ms,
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
                Ok(Err(e)) => Err(rt("the gRPC server failed", &e)),
                Err(e) => Err(rt("the gRPC server failed", &e)),
            };
        }
    };

    // Drain: refuse new sessions, report NOT_SERVING, let open streams end.
    let open = shared.active_streams.load(Ordering::SeqCst);
    tracing::info!(
        signal,
        open_sessions = open,
        drain_timeout_s = args.drain_timeout_s,
        "draining"
    );
    shared.draining.store(true, Ordering::SeqCst);
    health
        .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::NotServing)
        .await;
    health
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    let drain_deadline =
        tokio::time::Instant::now() + Duration::from_secs_f64(args.drain_timeout_s);
    let drained = tokio::select! {
        d = async {
            while shared.active_streams.load(Ordering::SeqCst) > 0 {
                if tokio::time::Instant::now() >= drain_deadline {
                    return false;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            true
        } => d,
        s = wait_for_signal() => {
            tracing::warn!(signal = s, "second signal: not waiting for open sessions");
            false
        }
    };
    if !drained {
        let left = shared.active_streams.load(Ordering::SeqCst);
        tracing::warn!(open_sessions = left, "ending the open sessions");
        shared.abort_sessions.send_replace(true);
        let wait_end = tokio::time::Instant::now() + Duration::from_secs(1);
        while shared.active_streams.load(Ordering::SeqCst) > 0
            && tokio::time::Instant::now() < wait_end
        {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
    // Stop accepting and close the connections (GOAWAY); give in-flight
    // unary calls and health watches a moment.
    let _ = stop_tx.send(());
    if tokio::time::timeout(Duration::from_secs(1), &mut server)
        .await
        .is_err()
    {
        server.abort();
    }
    if let Some(m) = metrics {
        m.abort();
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
