//! The gRPC service `freepush.v1.FreePush` (`freepush-server serve`).
//!
//! The front process (tokio + tonic) checks every request
//! ([`convert`]), keeps the sessions' observation slots and statistics, and
//! sends the solver work to N worker processes (`pool`, `worker`) over a
//! small framed protocol ([`protocol`]): Ipopt/MUMPS serialise solves within
//! a process, so parallelism needs processes. Each Control stream's
//! controller lives on one worker, pinned there when the stream is
//! configured, if admission control finds room for it on a worker
//! (`capacity`). Health (`grpc.health.v1`) and reflection (v1 and v1alpha) are
//! served beside it, and Prometheus text on `--metrics-listen` (`metrics`).
//! TLS (`tls`) and bearer tokens (`auth`) guard them as `security` says.
//!
//! This module holds the service itself (`Shared` and the `FreePush`
//! methods); `serve` runs the process around it: options,
//! logging, binding, the worker pool, signals, drain and shutdown.

mod auth;
mod calibrate;
mod capacity;
pub mod convert;
mod metrics;
mod pool;
pub mod protocol;
mod security;
mod serve;
mod session;
mod stats;
mod tls;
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

use convert::{invalid_argument, PlanInput, ProtoDefaults, SimulateInput, MAX_SIMULATE_COMPUTE_S};
use pool::Pool;
use protocol::{request, response};
use stats::{Stats, StepRecord};

pub use security::SecurityArgs;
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
    /// Simulate calls running at once (each on a thread of its own here, at
    /// a lower priority than the workers); a permit is held by that thread,
    /// so a cancelled call counts until its work has stopped.
    simulate_slots: Arc<Semaphore>,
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
            simulate_slots: Arc::new(Semaphore::new(workers.max(1))),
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
        self.stats
            .prometheus(&self.pool.snapshot(), self.pool.target_utilisation())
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
        // Put there by the token check, when the server has tokens.
        let caller = request.extensions().get::<auth::Caller>().cloned();
        let (tx, rx) = mpsc::channel(2);
        tokio::spawn(session::run(
            ctx.clone(),
            request.into_inner(),
            tx,
            permit,
            caller,
        ));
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
                config: freepush_config::to_wire(&input.config),
                budget_ms: input.config.mpc.deadline_ms,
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
        let slot = ctx
            .simulate_slots
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| Status::unavailable("the server is shutting down"))?;
        // Set when this call's future is dropped (the client cancelled or
        // its deadline passed): the roll-out stops at the next control.
        let cancelled = Arc::new(AtomicBool::new(false));
        let _cancel_on_drop = CancelOnDrop(cancelled.clone());
        // On a thread of its own at a lower scheduling priority: a Simulate
        // uses the CPU the solver workers leave, so that simulations
        // cannot slow the sessions' solves down. The slot goes with the
        // work: a cancelled call counts until its work has stopped.
        let (done, outcome) = tokio::sync::oneshot::channel();
        std::thread::Builder::new()
            .name("simulate".into())
            .spawn(move || {
                let _slot = slot;
                lower_this_threads_priority();
                let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    roll_out(&input, &cancelled)
                }))
                .map_err(|p| worker::panic_message(&*p));
                let _ = done.send(out);
            })
            .map_err(|e| Status::internal(format!("starting a simulation: {e}")))?;
        let outcome = outcome
            .await
            .map_err(|_| Status::internal("the simulation thread ended without an answer"))?
            .map_err(|what| Status::internal(format!("simulation failed: {what}")))?;
        match outcome {
            Ok(states) => Ok(Response::new(pb::SimulateReply {
                states: states.iter().map(convert::state_msg).collect(),
            })),
            Err(RollOutError::Cancelled) => Err(Status::cancelled("the simulation was cancelled")),
            Err(RollOutError::OverBudget { controls, took }) => Err(Status::resource_exhausted(format!(
                "the simulation took more than {MAX_SIMULATE_COMPUTE_S} s of computation \
                 ({took:.1?} for the first {controls} controls): ask for fewer controls per call"
            ))),
            Err(RollOutError::NonFinite { control, state }) => {
                Err(invalid_argument(freepush_model::ParamError::new(
                    format!("controls[{control}]"),
                    format!(
                        "the model diverged under this control: state value {state} ({}) is not finite",
                        freepush_model::state::STATE_NAMES[state]
                    ),
                )))
            }
        }
    }

    async fn get_stats(
        &self,
        _request: Request<pb::StatsRequest>,
    ) -> Result<Response<pb::StatsReply>, Status> {
        let pool = &self.0.pool;
        let mut reply = self
            .0
            .stats
            .reply(&pool.snapshot(), pool.target_utilisation());
        reply.step_ms_per_interval = pool.interval_cost_ms().unwrap_or(0.0);
        Ok(Response::new(reply))
    }
}

/// Nice value of the threads that run Simulate calls (the solver workers
/// run at the default 0).
const SIMULATE_NICE: libc::c_int = 10;

/// Lowers the calling thread's scheduling priority to [`SIMULATE_NICE`]
/// (Linux: a thread's nice value is its own). Best effort.
fn lower_this_threads_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority on the calling thread only.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, SIMULATE_NICE);
    }
}

/// Sets its flag when dropped.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Why a Simulate roll-out stopped before its last control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RollOutError {
    /// The call was cancelled.
    Cancelled,
    /// The first `controls` controls took `took`, over the budget
    /// ([`MAX_SIMULATE_COMPUTE_S`]).
    OverBudget { controls: usize, took: Duration },
    /// Control `control` left state value `state` non-finite: the reply
    /// would carry NaN or infinity, so the call is refused instead
    /// (INVALID_ARGUMENT naming `controls[control]`: the same request
    /// always diverges).
    NonFinite { control: usize, state: usize },
}

/// Exactly `freepush-server simulate` ([`freepush_model::Model::simulate`]):
/// the adaptive integrator per control, checking before each control that
/// the call is not `cancelled` and within its compute budget, and every
/// state for finiteness.
fn roll_out(
    input: &SimulateInput,
    cancelled: &AtomicBool,
) -> Result<Vec<freepush_model::State>, RollOutError> {
    roll_out_within(
        input,
        cancelled,
        Duration::from_secs_f64(MAX_SIMULATE_COMPUTE_S),
    )
}

fn roll_out_within(
    input: &SimulateInput,
    cancelled: &AtomicBool,
    budget: Duration,
) -> Result<Vec<freepush_model::State>, RollOutError> {
    let started = Instant::now();
    let model = input.config.model();
    let mut x = input.x0;
    let mut states = Vec::with_capacity(input.controls.len());
    for (control, u) in input.controls.iter().enumerate() {
        if cancelled.load(Ordering::Relaxed) {
            return Err(RollOutError::Cancelled);
        }
        let took = started.elapsed();
        if took > budget {
            return Err(RollOutError::OverBudget {
                controls: control,
                took,
            });
        }
        x = model.integrate(
            &x,
            u,
            input.dt,
            freepush_model::integrate::SIMULATE_TOLERANCE,
        );
        if let Some(state) = x.iter().position(|v| !v.is_finite()) {
            return Err(RollOutError::NonFinite { control, state });
        }
        states.push(x);
    }
    Ok(states)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(controls: usize) -> SimulateInput {
        SimulateInput {
            config: crate::Config::default(),
            x0: [0.0, 0.0, 0.0, 0.2, 0.1, 0.05, 0.02, 0.0, 0.0],
            controls: (0..controls)
                .map(|k| [0.1 * (k % 3) as f64 - 0.1, 0.05])
                .collect(),
            dt: 0.1,
        }
    }

    #[test]
    fn roll_out_is_the_model_simulation() {
        let input = input(12);
        let states = roll_out(&input, &AtomicBool::new(false)).unwrap();
        let expected = input
            .config
            .model()
            .simulate(&input.x0, &input.controls, input.dt);
        assert_eq!(states, expected);
    }

    #[test]
    fn a_cancelled_roll_out_stops_before_the_next_control() {
        let cancelled = AtomicBool::new(true);
        assert_eq!(
            roll_out(&input(5), &cancelled),
            Err(RollOutError::Cancelled)
        );
        // Cancelled in the middle: from another thread, while it runs.
        let input = input(MAX_SIMULATE_CONTROLS_FOR_TEST);
        let cancelled = Arc::new(AtomicBool::new(false));
        let flag = cancelled.clone();
        let started = Instant::now();
        let worker = std::thread::spawn(move || roll_out(&input, &flag));
        std::thread::sleep(Duration::from_millis(20));
        cancelled.store(true, Ordering::Relaxed);
        assert_eq!(worker.join().unwrap(), Err(RollOutError::Cancelled));
        assert!(started.elapsed() < Duration::from_secs(5));
    }

    /// Long enough that it cannot finish in 20 ms.
    const MAX_SIMULATE_CONTROLS_FOR_TEST: usize = convert::MAX_SIMULATE_CONTROLS;

    #[test]
    fn simulation_threads_run_at_a_lower_priority() {
        let nice = std::thread::spawn(|| {
            lower_this_threads_priority();
            // SAFETY: getpriority of the calling thread.
            unsafe {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                libc::getpriority(libc::PRIO_PROCESS, tid)
            }
        })
        .join()
        .unwrap();
        assert!(nice >= SIMULATE_NICE, "{nice}");
        // SAFETY: getpriority of this thread, which was not lowered.
        let here = unsafe {
            libc::getpriority(
                libc::PRIO_PROCESS,
                libc::syscall(libc::SYS_gettid) as libc::id_t,
            )
        };
        assert!(here < SIMULATE_NICE, "{here}");
    }

    #[test]
    fn a_roll_out_over_its_budget_stops() {
        let input = input(1000);
        match roll_out_within(&input, &AtomicBool::new(false), Duration::from_millis(1)) {
            Err(RollOutError::OverBudget { controls, took }) => {
                assert!(controls > 0 && controls < 1000, "{controls}");
                assert!(took >= Duration::from_millis(1));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn non_finite_states_are_refused_naming_the_control() {
        // Outside the accepted ranges (the API refuses these values): the
        // check itself, on a state that overflows.
        let mut input = input(3);
        input.x0[3] = f64::MAX;
        input.x0[4] = f64::MAX;
        match roll_out(&input, &AtomicBool::new(false)) {
            Err(RollOutError::NonFinite { control: 0, .. }) => {}
            other => panic!("{other:?}"),
        }
    }
}
