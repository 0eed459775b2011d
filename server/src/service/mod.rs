//! The gRPC service `freepush.v1.FreePush` (`freepush-server serve`).
//!
//! The front process (tokio + tonic) checks every request
//! ([`convert`]), keeps the sessions' observation slots and statistics, and
//! sends the solver work to N worker processes ([`pool`], [`worker`]) over a
//! small framed protocol ([`protocol`]): Ipopt/MUMPS serialise solves within
//! a process, so parallelism needs processes. Each Control stream's
//! controller lives on one worker, pinned there when the stream is
//! configured. Health (`grpc.health.v1`) and reflection (v1 and v1alpha) are
//! served beside it, and Prometheus text on `--metrics-listen` ([`metrics`]).
//!
//! This module holds the service itself ([`Shared`] and the `FreePush`
//! methods); [`serve`](mod@serve) runs the process around it: options,
//! logging, binding, the worker pool, signals, drain and shutdown.

pub mod convert;
mod metrics;
mod pool;
pub mod protocol;
mod serve;
mod session;
mod stats;
mod worker;

use std::pin::Pin as StdPin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use freepush_proto::v1 as pb;
use freepush_proto::v1::free_push_server::{FreePush, FreePushServer};
use tokio::sync::{mpsc, watch, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use convert::{invalid_argument, PlanInput, ProtoDefaults, SimulateInput};
use pool::Pool;
use protocol::{request, response};
use stats::{Stats, StepRecord};

pub use serve::{serve, LogFormat, ServeArgs};
pub use worker::worker_main;
// For `worker`, which logs as its front told it through the env.
use serve::init_logging_from_env;

/// The full name of the service, as health and reflection know it.
pub const SERVICE_NAME: &str = "freepush.v1.FreePush";

/// State shared by the service, the sessions and the metrics endpoint.
pub(crate) struct Shared {
    pool: Arc<Pool>,
    stats: Arc<Stats>,
    defaults: ProtoDefaults,
    max_sessions: usize,
    /// Control streams holding a place ([`session::SessionPermit`]).
    active_streams: OpenStreams,
    draining: AtomicBool,
    /// Set when the drain timeout passes: open sessions end with UNAVAILABLE.
    abort_sessions: watch::Sender<bool>,
    /// Simulate calls running at once (they run on blocking threads here).
    simulate_slots: Semaphore,
}

impl Shared {
    fn new(
        pool: Arc<Pool>,
        stats: Arc<Stats>,
        defaults: ProtoDefaults,
        max_sessions: usize,
    ) -> Self {
        let workers = pool.len();
        Shared {
            pool,
            stats,
            defaults,
            max_sessions,
            active_streams: OpenStreams::default(),
            draining: AtomicBool::new(false),
            abort_sessions: watch::channel(false).0,
            simulate_slots: Semaphore::new(workers.max(1)),
        }
    }

    /// Control streams open now.
    fn open_streams(&self) -> usize {
        self.active_streams.count()
    }

    /// Resolves once no Control stream is open (at once if none is).
    async fn streams_closed(&self) {
        self.active_streams.all_closed().await;
    }

    /// From now on new Control streams are refused with UNAVAILABLE.
    fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
    }

    /// Ends the open Control streams with UNAVAILABLE.
    fn abort_sessions(&self) {
        self.abort_sessions.send_replace(true);
    }

    /// The Prometheus text exposition (`GET /metrics`).
    fn prometheus(&self) -> String {
        self.stats.prometheus(self.pool.alive(), self.pool.len())
    }
}

/// The number of open Control streams, in a watch channel so that the drain
/// waits for zero without polling.
struct OpenStreams(watch::Sender<usize>);

impl Default for OpenStreams {
    fn default() -> Self {
        OpenStreams(watch::channel(0).0)
    }
}

impl OpenStreams {
    /// Takes a place; returns how many were open before.
    fn open(&self) -> usize {
        let mut before = 0;
        self.0.send_modify(|n| {
            before = *n;
            *n += 1;
        });
        before
    }

    /// Gives a place back (the session permit's Drop).
    fn close(&self) {
        self.0.send_modify(|n| *n = n.saturating_sub(1));
    }

    fn count(&self) -> usize {
        *self.0.borrow()
    }

    async fn all_closed(&self) {
        // The sender lives in `self`, so this only ends at zero.
        let _ = self.0.subscribe().wait_for(|n| *n == 0).await;
    }
}

/// The `FreePush` service with these message size limits.
fn grpc_service(shared: Arc<Shared>, max_message_bytes: usize) -> FreePushServer<FreePushService> {
    FreePushServer::new(FreePushService(shared))
        .max_decoding_message_size(max_message_bytes)
        .max_encoding_message_size(max_message_bytes)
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
        let open = ctx.active_streams.open();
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
        let input =
            PlanInput::from_proto(request.get_ref(), &ctx.defaults).map_err(invalid_argument)?;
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
        let input = SimulateInput::from_proto(request.get_ref(), &ctx.defaults)
            .map_err(invalid_argument)?;
        ctx.stats.simulate_call();
        let _slot = ctx
            .simulate_slots
            .acquire()
            .await
            .map_err(|_| Status::unavailable("the server is shutting down"))?;
        // Exactly `freepush-server simulate`: the adaptive integrator per control.
        let states = tokio::task::spawn_blocking(move || {
            input
                .config
                .model()
                .simulate(&input.x0, &input.controls, input.dt)
                .iter()
                .map(convert::state_msg)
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
