//! One Control stream: its configuration, the controller pinned to a
//! worker, and the newest-observation-wins loop.
//!
//! A reader task takes each message off the stream as it arrives: an
//! observation is checked, turned into a model state with
//! [`freepush_model::Model::estimate`] (rates from its twist, else by finite
//! difference with the previous *received* observation, so skipping one does
//! not coarsen the rates), and put in the single pending slot, replacing
//! (and counting as dropped) one that was still waiting. The processing loop
//! takes the pending observation, answers it (CONTACT_LOST / goal reached
//! without a solve, else one controller step on the worker) and sends the
//! reply; only then does it look at the slot again. So a slow solve never
//! builds a queue, and neither does a client that reads replies slowly.
//!
//! A client that floods its stream costs the front process the decoding of
//! every message, so a stream is read at most [`READ_RATE`] messages per
//! second (bursts of [`READ_BURST`]); beyond that the messages wait in the
//! transport and HTTP/2 flow control holds the client back. For that to
//! hold, a stream's flow-control window is small ([`STREAM_WINDOW_BYTES`])
//! and the connection's large ([`CONNECTION_WINDOW_BYTES`]): h2 also keeps a
//! budget of small unread DATA frames per connection (half its window) and
//! closes the whole connection with ENHANCE_YOUR_CALM
//! (`too_many_data_frames`) when it runs out. With hyper's 1 MiB windows,
//! four streams flooding an observation per frame (as grpcio sends them)
//! used it up within 0.3 s and took every stream of their connection with
//! them. Nothing is
//! solved for a client that has gone: the loop checks the reply stream
//! before each step and withdraws a step still waiting for its worker when
//! the client leaves ([`super::pool`] drops it unsent).
//!
//! Every step's reply leaves by the observation's receipt plus its budget
//! (`mpc.deadline_ms`): if the worker has not answered by then (queued
//! behind other work, descheduled, stopped), the front answers with the
//! fallback, the previous plan's next command or a stop, marked as a
//! missed deadline; the worker's late result only warm-starts the next
//! step.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use freepush_config::{BoxPath, PathFinish, PathTracker};
use freepush_model::{ContactEstimate, Model, Observation};
use freepush_proto::v1 as pb;
use tokio::sync::{mpsc, watch, Notify};
use tonic::{Status, Streaming};

use freepush_model::ParamError;

use super::auth::Caller;
use super::convert::{self, SessionSetup};
use super::pool::{lock, Pin};
use super::protocol::{self as wire, request, response};
use super::stats::StepRecord;
use super::Shared as Ctx;
use crate::controller::Controller;

static NEXT_SESSION: AtomicU64 = AtomicU64::new(1);

pub type ReplyTx = mpsc::Sender<Result<pb::ControlReply, Status>>;

/// Holds one of the `max-sessions` places while the stream lives.
pub struct SessionPermit(pub Arc<Ctx>);

impl Drop for SessionPermit {
    fn drop(&mut self) {
        self.0.active_streams.close();
    }
}

/// Messages a Control stream is read at, at most, per second (sustained):
/// ten times the fastest control loop worth planning for, far below what
/// a flooding client could make the front decode.
pub const READ_RATE: f64 = 1000.0;
/// Messages read at once beyond [`READ_RATE`] (a burst after a pause).
pub const READ_BURST: f64 = 100.0;

/// How long before a step's budget ends the front's reply timer is set
/// (at most a tenth of the budget, so that a budget of a few ms still
/// leaves the worker most of it): tokio's timer fires up to a millisecond
/// after its instant (it counts whole milliseconds), and the fallback must
/// still leave by the budget.
pub const TIMER_LEAD: Duration = Duration::from_millis(1);

/// The HTTP/2 flow-control window of each stream, bytes: what a client may
/// send on a stream beyond what the server has read (about 160
/// observations). It bounds the small DATA frames one flooding stream
/// leaves unread, so that their framing cost (h2 charges `256 - size`
/// bytes per frame under 256) stays far within the connection's budget.
pub const STREAM_WINDOW_BYTES: u32 = 16 << 10;

/// The HTTP/2 flow-control window of each connection, bytes. h2's budget
/// of small unread frames is half of it (8 MiB): more than 200 streams
/// ([`STREAM_WINDOW_BYTES`] each) full of 100-byte frames (an observation
/// and its gRPC prefix) cost. What a connection may leave unread is
/// bounded by its streams' windows, not by this.
pub const CONNECTION_WINDOW_BYTES: u32 = 16 << 20;

/// A token bucket: how long to wait before reading the next message.
struct ReadRate {
    tokens: f64,
    last: Instant,
}

impl ReadRate {
    fn new(now: Instant) -> Self {
        Self {
            tokens: READ_BURST,
            last: now,
        }
    }

    /// Takes one message's token at `now`; the wait until it is earned.
    fn take(&mut self, now: Instant) -> Duration {
        let earned = now.saturating_duration_since(self.last).as_secs_f64() * READ_RATE;
        self.tokens = (self.tokens + earned).min(READ_BURST) - 1.0;
        self.last = now;
        if self.tokens >= 0.0 {
            Duration::ZERO
        } else {
            Duration::from_secs_f64(-self.tokens / READ_RATE)
        }
    }
}

struct Pending {
    seq: u64,
    received: Instant,
    observation: Observation,
    estimate: ContactEstimate,
}

/// What a session pushes the box to: a pose goal, or a path ending at it.
#[derive(Clone, Default)]
struct Target {
    goal: [f64; 3],
    path: Option<Arc<BoxPath>>,
    /// Counts the changes, so the worker is sent a new path once.
    version: u64,
}

#[derive(Default)]
struct Slot {
    pending: Option<Pending>,
    target: Target,
    dropped: u64,
    closed: bool,
    error: Option<Status>,
}

struct Inbox {
    slot: Mutex<Slot>,
    notify: Notify,
}

impl Inbox {
    fn fail(&self, status: Status) {
        lock(&self.slot).error.get_or_insert(status);
        self.notify.notify_one();
    }
    fn close(&self) {
        lock(&self.slot).closed = true;
        self.notify.notify_one();
    }
}

enum Next {
    Observation(Box<Pending>, Target),
    End,
    Fail(Status),
}

/// Runs a Control stream to its end; every outcome goes into `out`.
pub async fn run(
    ctx: Arc<Ctx>,
    mut inbound: Streaming<pb::ControlRequest>,
    out: ReplyTx,
    permit: SessionPermit,
    caller: Option<Caller>,
) {
    let mut abort = ctx.abort_sessions.subscribe();
    let first = tokio::select! {
        m = inbound.message() => m,
        _ = aborted(&mut abort) => {
            let _ = out.send(Err(Status::unavailable("the server is shutting down"))).await;
            return;
        }
    };
    let setup = match first {
        Ok(Some(pb::ControlRequest {
            msg: Some(pb::control_request::Msg::Config(c)),
        })) => match SessionSetup::from_proto(&c, &ctx.defaults) {
            Ok(s) => s,
            Err(e) => {
                tracing::info!(error = %e, "session refused: invalid config");
                let _ = out.send(Err(convert::invalid_argument(e))).await;
                return;
            }
        },
        Ok(Some(pb::ControlRequest { msg: Some(other) })) => {
            let what = match other {
                pb::control_request::Msg::Observation(_) => "an observation",
                pb::control_request::Msg::Goal(_) => "a goal",
                pb::control_request::Msg::Path(_) => "a path",
                pb::control_request::Msg::Config(_) => unreachable!(),
            };
            let _ = out
                .send(Err(Status::failed_precondition(format!(
                    "the first message of a Control stream must be a config, got {what}"
                ))))
                .await;
            return;
        }
        Ok(Some(pb::ControlRequest { msg: None })) => {
            let _ = out
                .send(Err(convert::invalid_argument(ParamError::new(
                    "msg",
                    "one of config, observation or goal is required",
                ))))
                .await;
            return;
        }
        // Closed before configuring: nothing to answer.
        Ok(None) => return,
        // Broken, e.g. an oversized message: say so (a cancelled client is gone).
        Err(status) => {
            if status.code() != tonic::Code::Cancelled {
                tracing::info!(code = ?status.code(), error = %status.message(), "session refused");
                let _ = out.send(Err(status)).await;
            }
            return;
        }
    };

    let id = NEXT_SESSION.fetch_add(1, Ordering::Relaxed);
    let mut pin = match ctx
        .pool
        .open_session(id, &setup.config, &setup.settings)
        .await
    {
        Ok(p) => p,
        Err(e @ super::pool::WorkerError::AtCapacity(_)) => {
            ctx.stats.session_refused_at_capacity();
            tracing::info!(session = id, name = %setup.name, error = %e, "session refused: at capacity");
            let _ = out.send(Err(e.into())).await;
            return;
        }
        Err(e) => {
            tracing::warn!(session = id, error = %e, "session could not be opened on a worker");
            let _ = out.send(Err(e.into())).await;
            return;
        }
    };
    let caller = caller.map_or_else(String::new, |c| c.0.to_string());
    ctx.stats
        .session_opened(id, &setup.name, &caller, pin.worker());
    // The stats entry goes with the task, however it ends (a panic too).
    let _books = StatsEntry(&ctx, id);
    tracing::info!(
        session = id,
        name = %setup.name,
        caller = %caller,
        worker = pin.worker(),
        worker_pid = pin.pid,
        horizon = setup.config.mpc.horizon,
        deadline_ms = setup.config.mpc.deadline_ms,
        "session opened"
    );

    let inbox = Arc::new(Inbox {
        slot: Mutex::new(Slot {
            target: Target {
                goal: setup.goal.0,
                path: setup.path.clone(),
                version: 0,
            },
            ..Slot::default()
        }),
        notify: Notify::new(),
    });
    let reader = tokio::spawn(read_loop(
        inbound,
        inbox.clone(),
        setup.config.clone(),
        ctx.clone(),
        id,
    ));

    let outcome = process_loop(&ctx, &setup, &mut pin, &inbox, &out, &mut abort, id).await;
    reader.abort();
    let dropped = lock(&inbox.slot).dropped;
    match outcome {
        Ok(replies) => {
            tracing::info!(session = id, replies, dropped, "session ended");
        }
        Err(status) => {
            tracing::warn!(session = id, dropped, code = ?status.code(), error = %status.message(), "session ended with an error");
            let _ = out.send(Err(status)).await;
        }
    }
    drop(pin);
    drop(permit);
}

/// A live session's entry in the statistics, removed on drop.
struct StatsEntry<'a>(&'a Ctx, u64);

impl Drop for StatsEntry<'_> {
    fn drop(&mut self) {
        self.0.stats.session_closed(self.1);
    }
}

async fn read_loop(
    mut inbound: Streaming<pb::ControlRequest>,
    inbox: Arc<Inbox>,
    config: crate::Config,
    ctx: Arc<Ctx>,
    id: u64,
) {
    let model: Model = config.model();
    let mut previous: Option<(Observation, ContactEstimate)> = None;
    let mut rate = ReadRate::new(Instant::now());
    loop {
        let wait = rate.take(Instant::now());
        if !wait.is_zero() {
            tokio::time::sleep(wait).await;
        }
        let msg = match inbound.message().await {
            Ok(Some(m)) => m,
            Ok(None) => break,
            Err(status) => {
                // A transport error or an oversized message: the stream is done.
                if status.code() != tonic::Code::Cancelled {
                    inbox.fail(status);
                }
                break;
            }
        };
        match msg.msg {
            Some(pb::control_request::Msg::Observation(o)) => {
                let received = Instant::now();
                let checked = match convert::observation(&o) {
                    Ok(c) => c,
                    Err(e) => {
                        inbox.fail(convert::invalid_argument(e));
                        return;
                    }
                };
                let estimate =
                    model.estimate(&checked.observation, previous.as_ref().map(|(o, e)| (o, e)));
                if let Err(e) = rates_in_bounds(&estimate, &checked.observation, previous.as_ref())
                {
                    inbox.fail(convert::invalid_argument(e));
                    return;
                }
                previous = Some((checked.observation, estimate));
                let replaced = lock(&inbox.slot)
                    .pending
                    .replace(Pending {
                        seq: checked.seq,
                        received,
                        observation: checked.observation,
                        estimate,
                    })
                    .is_some();
                if replaced {
                    lock(&inbox.slot).dropped += 1;
                    ctx.stats.dropped(id);
                }
                inbox.notify.notify_one();
            }
            Some(pb::control_request::Msg::Goal(g)) => match convert::goal(&g) {
                Ok(g) => {
                    let t = &mut lock(&inbox.slot).target;
                    t.goal = g.0;
                    t.path = None;
                    t.version += 1;
                }
                Err(e) => {
                    inbox.fail(convert::invalid_argument(e));
                    return;
                }
            },
            Some(pb::control_request::Msg::Path(p)) => match convert::path(&p, &config) {
                Ok(p) => {
                    let t = &mut lock(&inbox.slot).target;
                    t.goal = p.end_goal();
                    t.path = Some(Arc::new(p));
                    t.version += 1;
                }
                Err(e) => {
                    inbox.fail(convert::invalid_argument(e));
                    return;
                }
            },
            Some(pb::control_request::Msg::Config(_)) => {
                inbox.fail(Status::failed_precondition(
                    "this Control stream is already configured; open a new stream for a new config",
                ));
                return;
            }
            None => {
                inbox.fail(convert::invalid_argument(ParamError::new(
                    "msg",
                    "one of config, observation or goal is required",
                )));
                return;
            }
        }
    }
    inbox.close();
}

/// The contact rates of `estimate` are finite and at most
/// [`convert::MAX_MAGNITUDE`], like every state value a request may give:
/// rates by finite difference over a tiny time step (client clocks a few
/// ulps apart) would reach the solver as 10³⁰⁰ or infinity.
fn rates_in_bounds(
    estimate: &ContactEstimate,
    obs: &Observation,
    previous: Option<&(Observation, ContactEstimate)>,
) -> Result<(), ParamError> {
    use freepush_model::state::ix;
    let rates = [estimate.state[ix::PHI_DOT], estimate.state[ix::D_DOT]];
    if rates
        .iter()
        .all(|r| r.is_finite() && r.abs() <= convert::MAX_MAGNITUDE)
    {
        return Ok(());
    }
    let gap = previous.map_or(f64::NAN, |(p, _)| obs.time - p.time);
    Err(ParamError::new(
        "observation.client_time",
        format!(
            "{} s after the previous observation: the rates derived from the two \
             (φ̇ = {:e}, ḋ = {:e}) are beyond {:e}",
            gap,
            rates[0],
            rates[1],
            convert::MAX_MAGNITUDE
        ),
    ))
}

async fn process_loop(
    ctx: &Ctx,
    setup: &SessionSetup,
    pin: &mut Pin,
    inbox: &Inbox,
    out: &ReplyTx,
    abort: &mut watch::Receiver<bool>,
    id: u64,
) -> Result<u64, Status> {
    let mut replies = 0u64;
    // The target version whose path the worker has, and the box's
    // progress on the current path.
    let mut worker_version: Option<u64> = None;
    let mut tracker = PathTracker::new();
    let mut tracked_version = 0u64;
    // The commands of the last replies, oldest first: the worker plans
    // from where those still in flight take the robot.
    let keep = freepush_config::MAX_DELAY_PERIODS;
    let mut in_flight: VecDeque<[f64; 2]> = VecDeque::with_capacity(keep + 1);
    // The observation the worker answered last.
    let mut worker_seq: Option<u64> = None;
    // The commands the fallback gives next, if the worker does not answer
    // in time (what it said with its last answer, less what was used since).
    let mut ahead: VecDeque<[f64; 2]> = VecDeque::new();
    loop {
        let next = loop {
            {
                let mut s = lock(&inbox.slot);
                if let Some(e) = s.error.take() {
                    break Next::Fail(e);
                }
                if let Some(p) = s.pending.take() {
                    break Next::Observation(Box::new(p), s.target.clone());
                }
                if s.closed {
                    break Next::End;
                }
            }
            tokio::select! {
                _ = inbox.notify.notified() => {}
                why = pin.worker_died() => break Next::Fail(Status::unavailable(why)),
                _ = aborted(abort) => {
                    break Next::Fail(Status::unavailable("the server is shutting down (drain timeout)"))
                }
                _ = out.closed() => break Next::End,
            }
        };
        let (p, target) = match next {
            Next::Observation(p, target) => (p, target),
            Next::End => return Ok(replies),
            Next::Fail(e) => return Err(e),
        };
        // Nothing is solved for a client that has gone; a step still
        // waiting for the worker is withdrawn when it goes.
        if out.is_closed() {
            return Ok(replies);
        }
        if tracked_version != target.version {
            tracked_version = target.version;
            tracker = PathTracker::new();
        }
        let send_path = target.path.is_some() && worker_version != Some(target.version);
        let (mut reply, called_worker) = tokio::select! {
            r = answer(ctx, setup, pin, &p, &target, &mut tracker, send_path, (&in_flight, worker_seq, &mut ahead), id) => r?,
            _ = out.closed() => return Ok(replies),
        };
        if send_path && called_worker {
            worker_version = Some(target.version);
        }
        if called_worker {
            worker_seq = Some(p.seq);
        }
        in_flight.push_back([reply.v, reply.omega]);
        if in_flight.len() > keep {
            in_flight.pop_front();
        }
        reply.dropped_observations = lock(&inbox.slot).dropped;
        let server_time = p.received.elapsed();
        reply.server_time_us = micros(server_time);
        if let Some(record) = reply_record(&reply, server_time) {
            ctx.stats.step(Some(id), &record);
        }
        if out.send(Ok(reply)).await.is_err() {
            return Ok(replies); // the client went away
        }
        replies += 1;
    }
}

/// Resolves once the drain timeout has passed.
async fn aborted(abort: &mut watch::Receiver<bool>) {
    let _ = abort.wait_for(|a| *a).await;
}

fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

/// The stats record of a reply that ran the solver (its transport overhead
/// was recorded with the call).
fn reply_record(reply: &pb::ControlReply, server_time: Duration) -> Option<StepRecord> {
    if reply.contact_lost || reply.goal_reached || reply.miss != pb::MissReason::None as i32 {
        return None;
    }
    Some(StepRecord {
        failed: reply.source != pb::CommandSource::Plan as i32,
        deadline_missed: reply.deadline_missed,
        solve_time: Duration::from_micros(reply.solve_time_us),
        server_time,
    })
}

#[allow(clippy::too_many_arguments)]
async fn answer(
    ctx: &Ctx,
    setup: &SessionSetup,
    pin: &Pin,
    p: &Pending,
    target: &Target,
    tracker: &mut PathTracker,
    send_path: bool,
    (in_flight, worker_seq, ahead): (&VecDeque<[f64; 2]>, Option<u64>, &mut VecDeque<[f64; 2]>),
    id: u64,
) -> Result<(pb::ControlReply, bool), Status> {
    let object = p.observation.object;
    let goal = target.goal;
    let mut goal_distance = (object[0] - goal[0]).hypot(object[1] - goal[1]);
    let separation = p.estimate.separation;
    let model = setup.config.model();
    let contact_lost = model.contact_lost(&p.estimate, setup.settings.contact_tolerance);
    let mut goal_reached = goal_distance <= setup.settings.goal_tolerance;
    // A path that holds its end keeps solving after arriving.
    let mut hold = false;
    let mut path_status = None;
    if let Some(path) = &target.path {
        // The session's one record of progress: judged here, planned
        // from by the worker (sent with the step).
        let status = tracker.observe(path, Controller::path_box(&model, &p.estimate.state));
        goal_distance = status.end_distance;
        goal_reached = status.at_end(setup.settings.goal_tolerance);
        hold = path.finish() == PathFinish::Hold;
        path_status = Some(status);
    }
    let mut reply = pb::ControlReply {
        seq: p.seq,
        goal_distance,
        contact_separation: separation,
        contact_lost,
        goal_reached,
        path_progress: path_status.map_or(0.0, |s| s.progress),
        path_remaining: path_status.map_or(0.0, |s| s.remaining),
        lateral_error: path_status.map_or(0.0, |s| s.lateral_error),
        ..Default::default()
    };
    if contact_lost || (goal_reached && !hold) {
        // No solve: stop the robot.
        reply.source = pb::CommandSource::Stop as i32;
        reply.status = if contact_lost {
            ctx.stats.contact_lost();
            pb::SolveStatus::ContactLost
        } else {
            ctx.stats.goal_reached();
            pb::SolveStatus::Unspecified
        } as i32;
        return Ok((reply, false));
    }
    let sent = Instant::now();
    let budget = Duration::from_secs_f64(setup.config.mpc.deadline_ms / 1e3);
    let waited = p.received.elapsed();
    let deadline_monotonic_ns =
        wire::monotonic_ns() + budget.saturating_sub(waited).as_nanos() as u64;
    let call = pin.call(request::Body::Step(wire::Step {
        session: id,
        state: p.estimate.state.to_vec(),
        goal: goal.to_vec(),
        include_plan: setup.settings.include_plan,
        deadline_monotonic_ns,
        in_flight: in_flight.iter().flatten().copied().collect(),
        contiguous: worker_seq.is_some_and(|s| s.checked_add(1) == Some(p.seq)),
        path_status: path_status.map(wire::PathProgress::from),
        path: target
            .path
            .as_deref()
            .filter(|_| send_path)
            .map_or_else(Vec::new, freepush_config::to_wire),
    }));
    // The reply leaves by the budget whatever the worker does: past it
    // the fallback answers, and the worker's late result (its request goes
    // on) is only the next step's warm start.
    let lead = TIMER_LEAD.min(budget / 10);
    let reply_by = tokio::time::Instant::from_std(p.received + budget.saturating_sub(lead));
    let Ok(result) = tokio::time::timeout_at(reply_by, call).await else {
        fall_back(&mut reply, ahead);
        tracing::debug!(
            session = id,
            seq = p.seq,
            source = reply.source,
            "the worker was late: answered with the fallback"
        );
        return Ok((reply, false));
    };
    let result = result.map_err(Status::from)?;
    let round_trip = sent.elapsed();
    let response::Body::Stepped(r) = result else {
        return Err(Status::internal(format!(
            "unexpected worker answer to a step: {result:?}"
        )));
    };
    ctx.stats
        .transport(round_trip.saturating_sub(Duration::from_nanos(r.handle_time_ns)));
    reply.v = r.v;
    reply.omega = r.omega;
    reply.status = r.status;
    reply.source = r.source;
    reply.iterations = r.iterations;
    reply.solve_time_us = r.solve_time_ns / 1000;
    reply.deadline_missed = r.deadline_missed;
    reply.push_force = r.push_force;
    reply.stalled = r.stalled;
    reply.rerouted = r.rerouted;
    reply.miss = r.miss;
    reply.reroutes = r.reroutes;
    reply.reroute_travel = r.reroute_travel;
    if target.path.is_none() {
        ctx.stats.pose_goal(
            id,
            target.version,
            r.reroutes,
            r.reroute_travel,
            r.miss != 0,
        );
    }
    reply.friction_mu_estimate = r.friction_mu_estimate;
    reply.delay_periods = r.delay_periods;
    reply.adjusted_fields = r.adjustments.into_iter().map(|a| a.field).collect();
    reply.plan = r.plan;
    *ahead = r.ahead.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    Ok((reply, true))
}

/// Makes `reply` the fallback of a step the worker did not answer within
/// its budget: the next command of the last plan (`ahead`, which it
/// uses up), or a stop; marked as a missed deadline like the worker's own
/// fallbacks (`DEADLINE_REACHED`, source `PREVIOUS_PLAN` or `STOP`).
fn fall_back(reply: &mut pb::ControlReply, ahead: &mut VecDeque<[f64; 2]>) {
    let (command, source) = match ahead.pop_front() {
        Some(c) => (c, pb::CommandSource::PreviousPlan),
        None => ([0.0, 0.0], pb::CommandSource::Stop),
    };
    reply.v = command[0];
    reply.omega = command[1];
    reply.source = source as i32;
    reply.status = pb::SolveStatus::DeadlineReached as i32;
    reply.deadline_missed = true;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_from_observations_a_few_ulps_apart_are_refused() {
        let model = crate::Config::default().model();
        let at = |time: f64, y: f64| Observation {
            time,
            robot: [0.0, y, 0.0],
            v: 0.0,
            omega: 0.0,
            object: model.object_pose(&[0.0; 9]),
            object_twist: None,
        };
        let first = at(0.0, 0.0);
        let e0 = model.estimate(&first, None);
        let previous = Some((first, e0));
        for (time, ok) in [(0.1, true), (1e-6, true), (1e-300, false), (5e-324, false)] {
            let second = at(time, 0.01);
            let e1 = model.estimate(&second, previous.as_ref().map(|(o, e)| (o, e)));
            let checked = rates_in_bounds(&e1, &second, previous.as_ref());
            assert_eq!(checked.is_ok(), ok, "{time}: {e1:?}");
            if let Err(e) = checked {
                assert_eq!(e.field, "observation.client_time");
            }
        }
    }

    #[test]
    fn the_front_falls_back_on_the_plan_ahead_then_stops() {
        let mut ahead: VecDeque<[f64; 2]> = [[0.1, 0.2], [0.3, -0.1]].into();
        let mut replies = Vec::new();
        for _ in 0..3 {
            let mut r = pb::ControlReply::default();
            fall_back(&mut r, &mut ahead);
            assert!(r.deadline_missed);
            assert_eq!(r.status, pb::SolveStatus::DeadlineReached as i32);
            replies.push((r.v, r.omega, r.source));
        }
        let (previous, stop) = (
            pb::CommandSource::PreviousPlan as i32,
            pb::CommandSource::Stop as i32,
        );
        assert_eq!(
            replies,
            vec![
                (0.1, 0.2, previous),
                (0.3, -0.1, previous),
                (0.0, 0.0, stop)
            ]
        );
    }

    #[test]
    fn reading_is_limited_to_the_rate_after_a_burst() {
        let t0 = Instant::now();
        let mut r = ReadRate::new(t0);
        for _ in 0..READ_BURST as usize {
            assert_eq!(r.take(t0), Duration::ZERO);
        }
        // The burst is spent: one message per 1/READ_RATE s.
        let wait = r.take(t0);
        assert!(
            (wait.as_secs_f64() - 1.0 / READ_RATE).abs() < 1e-9,
            "{wait:?}"
        );
        let t1 = t0 + wait;
        let wait = r.take(t1);
        assert!(
            (wait.as_secs_f64() - 1.0 / READ_RATE).abs() < 1e-9,
            "{wait:?}"
        );
        // A second's pause earns the burst back, no more.
        let t2 = t1 + Duration::from_secs(1);
        for _ in 0..READ_BURST as usize {
            assert_eq!(r.take(t2), Duration::ZERO);
        }
        assert!(r.take(t2) > Duration::ZERO);
    }
}
