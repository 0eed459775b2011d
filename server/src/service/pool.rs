//! The front process's side of the solver workers: spawns N
//! `freepush-server worker` processes, sends them requests, routes their
//! responses back by id, admits and pins sessions by their measured
//! demand ([`capacity`]: each queue books its worker's busy time and its
//! sessions' share of it), and restarts a worker that dies (failing only
//! the requests and sessions it had).
//!
//! A worker solves one request at a time and a solve cannot be
//! interrupted, so the order of its work is decided here, not in the pipe:
//! each worker has a [`Queue`] and at most one request (`Open`, `Step`,
//! `Plan`) written to the process at a time. Steps of sessions that leave
//! the worker time between their steps (robots at their control rate) go
//! first, in arrival order (ordering them by deadline instead showed no
//! gain under `freepush load`, where every robot has the same budget and
//! so deadline order is receipt order; docs/decisions/admission.md); then
//! sessions' `Open`s and Plans; last the steps of sessions that keep the
//! worker busy (a client flooding its stream). Requests whose caller has gone (a cancelled stream, a dropped
//! Plan) are dropped before they are sent. On a worker shared by sessions,
//! a Plan and a busy session's step may hold it for at most half the
//! tightest step budget of the other sessions there ([`Queue::slice_ms`]):
//! a step that arrives while it runs still has half its budget, and a
//! robot's step that arrives stops such sliced work at its solver's next
//! iteration ([`Queue::preempted_by`]), which matters when another process
//! shares the cores and iterations grow longer than the slice. Plans
//! prefer a worker without sessions, where they keep their whole budget,
//! and new sessions avoid a worker a Plan holds.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use tokio::io::AsyncWriteExt;
use tokio::process::{Child, Command};
use tokio::sync::{mpsc, oneshot, watch};

use freepush_config::{Config, LinearSolver, SessionSettings};

use super::capacity::{self, BusyWindow, IntervalCosts, Refusal, SessionLoad, WorkerLoad};
use super::protocol::{self as wire, request, response};
use super::stats::Stats;
use super::worker::{WORKER_INDEX_ENV, WORKER_SEED_ENV};

/// Why a worker request failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum WorkerError {
    /// The worker died (or was being restarted) before answering.
    #[error("{0}")]
    Gone(String),
    /// Admission refused the session: the workers are at capacity.
    #[error("{0}")]
    AtCapacity(Refusal),
    /// The worker answered with an error.
    #[error("{message}")]
    Failed {
        kind: wire::FailureKind,
        message: String,
    },
}

impl From<WorkerError> for tonic::Status {
    fn from(e: WorkerError) -> Self {
        match e {
            WorkerError::Gone(m) => tonic::Status::unavailable(m),
            WorkerError::AtCapacity(r) => tonic::Status::resource_exhausted(r.to_string()),
            WorkerError::Failed { message, .. } => tonic::Status::internal(message),
        }
    }
}

type Reply = Result<response::Body, WorkerError>;

/// One running worker process (one "generation" of a slot).
struct Live {
    generation: u64,
    pid: u32,
    tx: mpsc::UnboundedSender<Vec<u8>>,
    pending: HashMap<u64, oneshot::Sender<Reply>>,
}

struct Slot {
    index: usize,
    live: Mutex<Option<Live>>,
    /// The generation that died last and why (sessions of it watch this).
    died: watch::Sender<(u64, String)>,
    /// The work waiting for this worker, and the sessions pinned to it.
    /// Lock order: `queue` before `live`.
    queue: Mutex<Queue>,
}

impl Slot {
    /// (sessions pinned here, one-shot requests waiting or running here).
    fn load(&self) -> (usize, usize) {
        let q = lock(&self.queue);
        (q.sessions(), q.one_shots())
    }

    /// This worker as admission sees it at `now`; `held`: whether a
    /// one-shot request may hold it for more than `hold_ms` from now.
    fn admission_load(&self, now: Instant, hold_ms: f64, cost: IntervalCosts) -> WorkerLoad {
        let alive = lock(&self.live).is_some();
        let q = lock(&self.queue);
        WorkerLoad {
            index: self.index,
            sessions: q.sessions(),
            demand: q.demand(now, cost),
            alive,
            held: q
                .one_shot_until()
                .is_some_and(|until| until > now + Duration::from_secs_f64(hold_ms / 1e3)),
        }
    }
}

/// Whose work a queued request is: a session's (its `Open` and its
/// steps) or one-shot work (`Plan`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    Session(u64),
    OneShot,
}

/// A request waiting for its worker.
struct Job {
    id: u64,
    lane: Lane,
    /// Whether it is a session's step (not its `Open`).
    step: bool,
    /// The worker generation it is for (`None`: any).
    generation: Option<u64>,
    /// Arrival order.
    order: u64,
    body: request::Body,
    reply: oneshot::Sender<Reply>,
}

/// The request the worker process is working on.
struct Running {
    id: u64,
    lane: Lane,
    step: bool,
    since: Instant,
    /// Its budget, for one-shot work (when it ends at the latest).
    budget: Option<Duration>,
    /// Whether it was cut to a slice ([`Queue::slice_ms`]): work that may
    /// be stopped early for a robot's step ([`Queue::preempted_by`]).
    sliced: bool,
}

/// A session whose next step follows the answer to its last one within
/// this much, on average, keeps its worker busy: a client flooding its
/// stream, or one running lock-step as fast as it can. A robot at its
/// control rate leaves most of a period between them (95 ms at 10 Hz).
pub const BUSY_GAP: Duration = Duration::from_millis(5);

/// The shortest slice a step or Plan is cut to on a shared worker, ms: a
/// session with a tighter budget cannot make its neighbours' slices
/// shorter than this.
pub const MIN_SLICE_MS: f64 = 10.0;

/// A session pinned to a worker, as its queue sees it.
#[derive(Debug, Clone)]
struct Flow {
    /// Step budget (`mpc.deadline_ms`).
    budget_ms: f64,
    /// When its last step was answered (while it has none waiting).
    idle_since: Option<Instant>,
    /// Time from the answer to one step to the arrival of the next,
    /// averaged (halved each step); unknown before its second step.
    gap: Option<Duration>,
    /// What it costs the worker.
    load: SessionLoad,
}

impl Flow {
    fn busy(&self) -> bool {
        self.gap.is_some_and(|g| g < BUSY_GAP)
    }
}

/// One worker's waiting work. The next request is the earliest of the
/// first class that has one:
///
/// 1. steps of sessions that leave the worker time between their steps
///    (robots at their control rate), in arrival order as if there were
///    no queue;
/// 2. setting-up and one-shot work: sessions' `Open`s and Plans;
/// 3. steps of sessions that keep the worker busy ([`BUSY_GAP`]): a
///    client that floods its stream gets what the others leave.
///
/// On a worker shared by sessions the work that could delay a neighbour
/// past its budget is cut to a slice ([`Queue::slice_ms`]): every Plan,
/// and the steps of busy sessions. A session's first step (a cold start,
/// the longest kind) is not cut. A robot's step that arrives while such
/// sliced work runs stops it at the solver's next iteration
/// ([`Queue::preempted_by`]).
#[derive(Default)]
struct Queue {
    waiting: Vec<Job>,
    running: Option<Running>,
    /// The sessions pinned here, by id.
    sessions: HashMap<u64, Flow>,
    arrivals: u64,
    /// When the worker worked, over the last [`capacity::WINDOW`].
    busy: BusyWindow,
}

impl Queue {
    /// A session is pinned here with step budget `budget_ms`.
    fn open(&mut self, session: u64, budget_ms: f64, load: SessionLoad) {
        self.sessions.insert(
            session,
            Flow {
                budget_ms,
                idle_since: None,
                gap: None,
                load,
            },
        );
    }

    /// The share of the last [`capacity::WINDOW`] the worker was busy.
    fn utilisation(&self, now: Instant) -> f64 {
        self.busy.share(now, self.running.as_ref().map(|r| r.since))
    }

    /// The demand of session `s` pinned here, if it is; `cost`: the
    /// server's mean step time per interval, ms (for the priors).
    fn session_demand(&self, s: u64, now: Instant, cost: IntervalCosts) -> Option<(f64, bool)> {
        let f = self.sessions.get(&s)?;
        let running = self
            .running
            .as_ref()
            .filter(|r| r.lane == Lane::Session(s))
            .map(|r| r.since);
        Some((f.load.demand(now, running, cost), f.load.measured(now)))
    }

    /// The sessions' demand here, summed.
    fn demand(&self, now: Instant, cost: IntervalCosts) -> f64 {
        self.sessions
            .keys()
            .filter_map(|&s| self.session_demand(s, now, cost))
            .map(|(d, _)| d)
            .sum()
    }

    /// A session is gone: its waiting requests are dropped unsent.
    fn close(&mut self, session: u64) {
        self.sessions.remove(&session);
        self.waiting.retain(|j| j.lane != Lane::Session(session));
    }

    fn sessions(&self) -> usize {
        self.sessions.len()
    }

    fn one_shots(&self) -> usize {
        let running = self
            .running
            .as_ref()
            .is_some_and(|r| r.lane == Lane::OneShot);
        usize::from(running)
            + self
                .waiting
                .iter()
                .filter(|j| j.lane == Lane::OneShot)
                .count()
    }

    fn busy(&self, lane: Lane) -> bool {
        match lane {
            Lane::Session(s) => self.sessions.get(&s).is_some_and(Flow::busy),
            Lane::OneShot => false,
        }
    }

    fn push(
        &mut self,
        id: u64,
        lane: Lane,
        generation: Option<u64>,
        body: request::Body,
        reply: oneshot::Sender<Reply>,
        now: Instant,
    ) {
        let step = matches!(body, request::Body::Step(_));
        if let (Lane::Session(s), true) = (lane, step) {
            if let Some(f) = self.sessions.get_mut(&s) {
                if let Some(idle) = f.idle_since.take() {
                    let gap = now.saturating_duration_since(idle);
                    f.gap = Some(f.gap.map_or(gap, |g| (g + gap) / 2));
                }
            }
        }
        self.arrivals += 1;
        self.waiting.push(Job {
            id,
            lane,
            step,
            generation,
            order: self.arrivals,
            body,
            reply,
        });
    }

    /// The next request to send, if the worker is free (see [`Queue`]).
    /// Requests nobody waits for any more are dropped on the way.
    fn next(&mut self) -> Option<Job> {
        if self.running.is_some() {
            return None;
        }
        self.waiting.retain(|j| !j.reply.is_closed());
        let class = |j: &Job| match (j.lane, j.step) {
            (Lane::Session(_), true) if self.busy(j.lane) => 2,
            (Lane::Session(_), true) => 0,
            _ => 1,
        };
        let i = self
            .waiting
            .iter()
            .enumerate()
            .min_by_key(|(_, j)| (class(j), j.order))?
            .0;
        Some(self.waiting.swap_remove(i))
    }

    /// Request `id` of `lane` (from [`Queue::next`]; `step`: a session's
    /// step) was written to the worker at `now`; `budget`: how long it may
    /// take, if known.
    fn started(
        &mut self,
        id: u64,
        lane: Lane,
        step: bool,
        budget: Option<Duration>,
        sliced: bool,
        now: Instant,
    ) {
        self.running = Some(Running {
            id,
            lane,
            step,
            since: now,
            budget,
            sliced,
        });
    }

    /// The running request to stop now because a step of `lane` arrived:
    /// one cut to a slice (a Plan, or a flooding session's step, on a
    /// shared worker; not a newcomer's first step, whose stop cost a fleet
    /// starting together one missed step per robot,
    /// docs/decisions/preemption.md) when the arrival is a step of a robot at its control
    /// rate (the first class of [`Queue`]). The slice bounds how long such
    /// work holds the worker when it has the CPU to itself; when the
    /// machine is busy (another process on the cores) an iteration takes
    /// longer and the slice's end is only seen at the next one, so the
    /// robot's step would still wait. Stopped, the work answers as a
    /// deadline cut with its last iterate, like a slice that ended.
    fn preempted_by(&self, lane: Lane, step: bool) -> Option<u64> {
        let robot_step = step && matches!(lane, Lane::Session(_)) && !self.busy(lane);
        self.running
            .as_ref()
            .filter(|r| robot_step && r.lane != lane && r.sliced)
            .map(|r| r.id)
    }

    /// When the running one-shot request ends at the latest.
    fn one_shot_until(&self) -> Option<Instant> {
        self.running
            .as_ref()
            .filter(|r| r.lane == Lane::OneShot)
            .and_then(|r| r.budget.map(|b| r.since + b))
    }

    /// The answer to request `id` arrived at `now`: `None` when it was not
    /// the running one, else, for a session's warm step (after its first
    /// [`capacity::WARM_AFTER_STEPS`]), its linear solver and the time it
    /// took per horizon interval, ms.
    fn finished(&mut self, id: u64, now: Instant) -> Option<Option<(LinearSolver, f64)>> {
        match self.running.take() {
            Some(r) if r.id == id => {
                self.busy.record(r.since, now);
                let mut per_interval = None;
                if let Lane::Session(s) = r.lane {
                    // A closed session's flow stays closed.
                    if let Some(f) = self.sessions.get_mut(&s) {
                        f.load.worked(r.since, now, r.step);
                        if r.step {
                            f.idle_since = Some(now);
                        }
                        if r.step && f.load.steps() > capacity::WARM_AFTER_STEPS {
                            let took = now.saturating_duration_since(r.since);
                            let ms = took.as_secs_f64() * 1e3 / f64::from(f.load.horizon.max(1));
                            per_interval = Some((f.load.solver, ms));
                        }
                    }
                }
                Some(per_interval)
            }
            other => {
                self.running = other;
                None
            }
        }
    }

    /// The worker process is gone: nothing runs on it any more.
    fn reset(&mut self) {
        self.running = None;
    }

    /// The longest a request of `lane` may hold this worker, ms, if it is
    /// to be cut: half the tightest step budget of the other sessions
    /// pinned here (at least [`MIN_SLICE_MS`]), so that a step arriving
    /// while it runs keeps half its budget. One-shot work is cut whenever
    /// sessions are pinned here; a session's step only when others are and
    /// the session keeps the worker busy. (A session's first, cold step is
    /// not cut: cutting it cost 20 sessions ramping up at 10 Hz on 2
    /// workers 4 to 63 misses per 3800 replies, against 0 to 4.) `None`:
    /// not cut.
    fn slice_ms(&self, lane: Lane) -> Option<f64> {
        if let Lane::Session(_) = lane {
            if self.sessions.len() < 2 || !self.busy(lane) {
                return None;
            }
        }
        self.sessions
            .iter()
            .filter(|(id, _)| lane != Lane::Session(**id))
            .map(|(_, f)| f.budget_ms)
            .reduce(f64::min)
            .map(|b| (b / 2.0).max(MIN_SLICE_MS))
    }
}

/// Cancels request `id` (if set) on its worker when dropped: a call whose
/// caller went away before the answer.
struct CancelUnanswered<'a> {
    pool: &'a Pool,
    slot: &'a Slot,
    id: Option<u64>,
}

impl Drop for CancelUnanswered<'_> {
    fn drop(&mut self) {
        if let Some(id) = self.id {
            self.pool.cancel_running(self.slot, |r| r.id == id);
        }
    }
}

/// Cuts the budget of `body` (a Plan or a step) to `slice_ms` from now.
fn cut_to_slice(body: &mut request::Body, slice_ms: f64) {
    match body {
        request::Body::Plan(p) => cap_plan_budget(p, slice_ms),
        request::Body::Step(s) => {
            let end = wire::monotonic_ns().saturating_add((slice_ms * 1e6) as u64);
            if s.deadline_monotonic_ns == 0 || s.deadline_monotonic_ns > end {
                s.deadline_monotonic_ns = end;
            }
        }
        _ => {}
    }
}

/// Caps the solve budget of a Plan to `cap_ms`.
fn cap_plan_budget(p: &mut wire::PlanCall, cap_ms: f64) {
    if p.budget_ms > cap_ms {
        tracing::debug!(
            deadline_ms = p.budget_ms,
            cap_ms,
            "plan on a worker with live sessions: budget cut to a slice"
        );
        p.budget_ms = cap_ms;
    }
}

pub struct Pool {
    slots: Vec<Arc<Slot>>,
    next_id: AtomicU64,
    exe: PathBuf,
    /// Environment of every worker (log settings, template seeding).
    worker_env: Vec<(String, String)>,
    shutting_down: AtomicBool,
    shutdown: watch::Sender<bool>,
    supervisors: Mutex<Vec<tokio::task::JoinHandle<()>>>,
    stats: Arc<Stats>,
    /// Capacity of each worker for sessions' demand (`--target-utilisation`).
    target_utilisation: f64,
    /// Held while a session is placed, so that two arriving at once are
    /// admitted against each other's demand.
    placing: Mutex<()>,
    /// Mean step time per horizon interval, ms, per linear solver, over
    /// the recent steps of all sessions (exponentially weighted).
    interval_costs: Mutex<IntervalCosts>,
}

/// One worker's load, for `GetStats` and `/metrics`.
#[derive(Debug, Clone)]
pub struct WorkerSnapshot {
    pub index: usize,
    pub alive: bool,
    /// Busy share of the last [`capacity::WINDOW`].
    pub utilisation: f64,
    /// Its sessions' demand, summed.
    pub demand: f64,
    /// (session, demand, whether measured) of the sessions pinned here.
    pub sessions: Vec<(u64, f64, bool)>,
}

/// A session's place on a worker; unpins on drop.
pub struct Pin {
    pool: Arc<Pool>,
    slot: Arc<Slot>,
    pub generation: u64,
    pub session: u64,
    pub pid: u32,
    died: watch::Receiver<(u64, String)>,
}

impl Pin {
    pub fn worker(&self) -> usize {
        self.slot.index
    }

    /// Resolves when this session's worker process has died.
    pub async fn worker_died(&mut self) -> String {
        let generation = self.generation;
        match self.died.wait_for(|d| d.0 >= generation).await {
            Ok(d) => d.1.clone(),
            Err(_) => format!("solver worker {} is gone", self.slot.index),
        }
    }

    pub async fn call(&self, body: request::Body) -> Reply {
        self.pool
            .call(
                &self.slot,
                Some(self.generation),
                Lane::Session(self.session),
                body,
            )
            .await
    }
}

impl Drop for Pin {
    fn drop(&mut self) {
        lock(&self.slot.queue).close(self.session);
        // A step of this session still solving has nobody to answer.
        let session = Lane::Session(self.session);
        self.pool.cancel_running(&self.slot, |r| r.lane == session);
        // Best effort: a dead or restarted worker has forgotten it anyway.
        self.pool.send_only(
            &self.slot,
            self.generation,
            request::Body::Close(wire::Close {
                session: self.session,
            }),
        );
    }
}

/// The load a session of `config` puts on a worker, opened at `now`: its
/// horizon, period and linear solver.
fn session_load(config: &Config, now: Instant) -> SessionLoad {
    let mpc = &config.mpc;
    SessionLoad::new(now, mpc.horizon as u32, mpc.dt, mpc.linear_solver)
}

impl Pool {
    /// Starts `n` workers and waits until each answers a ping.
    pub async fn start(
        n: usize,
        worker_env: Vec<(String, String)>,
        stats: Arc<Stats>,
        target_utilisation: f64,
    ) -> Result<Arc<Pool>, String> {
        let exe = std::env::current_exe().map_err(|e| format!("locating the executable: {e}"))?;
        let pool = Arc::new(Pool {
            slots: (0..n)
                .map(|index| {
                    Arc::new(Slot {
                        index,
                        live: Mutex::new(None),
                        died: watch::channel((0, String::new())).0,
                        queue: Mutex::new(Queue::default()),
                    })
                })
                .collect(),
            next_id: AtomicU64::new(1),
            exe,
            worker_env,
            shutting_down: AtomicBool::new(false),
            shutdown: watch::channel(false).0,
            supervisors: Mutex::new(Vec::new()),
            stats,
            target_utilisation,
            placing: Mutex::new(()),
            interval_costs: Mutex::new(IntervalCosts::default()),
        });
        if raise_front_priority() {
            tracing::debug!(
                nice = FRONT_NICE,
                "the front's threads run at a raised priority"
            );
        }
        let mut ready = Vec::new();
        for slot in &pool.slots {
            let (tx, rx) = oneshot::channel();
            let handle = tokio::spawn(supervise(pool.clone(), slot.clone(), Some(tx)));
            lock(&pool.supervisors).push(handle);
            ready.push(rx);
        }
        for (i, rx) in ready.into_iter().enumerate() {
            match tokio::time::timeout(Duration::from_secs(30), rx).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => return Err(format!("solver worker {i}: {e}")),
                _ => return Err(format!("solver worker {i} did not start")),
            }
        }
        Ok(pool)
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Process ids of the live workers (index, pid).
    pub fn pids(&self) -> Vec<(usize, Option<u32>)> {
        self.slots
            .iter()
            .map(|s| (s.index, lock(&s.live).as_ref().map(|l| l.pid)))
            .collect()
    }

    pub fn target_utilisation(&self) -> f64 {
        self.target_utilisation
    }

    /// Each worker's utilisation and its sessions' demand now.
    pub fn snapshot(&self) -> Vec<WorkerSnapshot> {
        let now = Instant::now();
        let cost = self.interval_costs();
        self.slots
            .iter()
            .map(|s| {
                let alive = lock(&s.live).is_some();
                let q = lock(&s.queue);
                let sessions: Vec<(u64, f64, bool)> = q
                    .sessions
                    .keys()
                    .filter_map(|&id| q.session_demand(id, now, cost).map(|(d, m)| (id, d, m)))
                    .collect();
                WorkerSnapshot {
                    index: s.index,
                    alive,
                    utilisation: q.utilisation(now),
                    demand: sessions.iter().map(|(_, d, _)| d).sum(),
                    sessions,
                }
            })
            .collect()
    }

    /// Mean step time per horizon interval of the recent steps of the
    /// default configuration's linear solver, ms.
    pub fn interval_cost_ms(&self) -> Option<f64> {
        self.interval_costs().get(LinearSolver::default())
    }

    /// Mean step time per horizon interval of the recent steps, per linear solver.
    pub fn interval_costs(&self) -> IntervalCosts {
        *lock(&self.interval_costs)
    }

    /// Opens a session, if admitted ([`capacity::admit`]: it must fit
    /// within the target utilisation of the worker it goes to, by the
    /// measured demand of the sessions there and its own prior), on the
    /// live worker with the least demand, avoiding one held by a long
    /// Plan (its first step would wait for it: a solve cannot be
    /// interrupted).
    pub async fn open_session(
        self: &Arc<Self>,
        session: u64,
        config: &Config,
        settings: &SessionSettings,
    ) -> Result<Pin, WorkerError> {
        let budget_ms = config.mpc.deadline_ms;
        let slot = {
            let _placing = lock(&self.placing);
            let now = Instant::now();
            let cost = self.interval_costs();
            let load = session_load(config, now);
            let loads: Vec<WorkerLoad> = self
                .slots
                .iter()
                .map(|s| s.admission_load(now, budget_ms / 2.0, cost))
                .collect();
            let index = capacity::admit(&loads, load.prior(cost), self.target_utilisation)
                .ok_or_else(|| WorkerError::Gone("no solver worker is available".into()))?
                .map_err(WorkerError::AtCapacity)?;
            let slot = self.slots[index].clone();
            lock(&slot.queue).open(session, budget_ms, load);
            slot
        };
        self.pin(slot, session, config, settings).await
    }

    /// Opens `session` on worker `index` whatever its load (the start-up
    /// calibration's own session, [`super::calibrate`]).
    pub(super) async fn open_on(
        self: &Arc<Self>,
        index: usize,
        session: u64,
        config: &Config,
        settings: &SessionSettings,
    ) -> Result<Pin, WorkerError> {
        let slot = self.slots[index].clone();
        let load = session_load(config, Instant::now());
        lock(&slot.queue).open(session, config.mpc.deadline_ms, load);
        self.pin(slot, session, config, settings).await
    }

    /// Sets the mean step time per horizon interval of `solver`, ms (what
    /// the start-up calibration measured; later steps move it on).
    pub(super) fn set_interval_cost_ms(&self, solver: LinearSolver, ms: f64) {
        lock(&self.interval_costs).set(solver, ms);
    }

    /// Pins `session`, already booked on `slot`'s queue, and opens its
    /// controller there with the session's checked configuration and
    /// settings.
    async fn pin(
        self: &Arc<Self>,
        slot: Arc<Slot>,
        session: u64,
        config: &Config,
        settings: &SessionSettings,
    ) -> Result<Pin, WorkerError> {
        let (generation, pid) = match lock(&slot.live).as_ref() {
            Some(l) => (l.generation, l.pid),
            None => (u64::MAX, 0),
        };
        let pin = Pin {
            pool: self.clone(),
            died: slot.died.subscribe(),
            slot,
            generation,
            session,
            pid,
        };
        match pin
            .call(request::Body::Open(wire::Open {
                session,
                config: freepush_config::to_wire(config),
                settings: freepush_config::to_wire(settings),
            }))
            .await?
        {
            response::Body::Opened(_) => Ok(pin),
            other => Err(unexpected(&other)),
        }
    }

    /// A one-shot call, preferably on a live worker without sessions (the
    /// fewest one-shot requests there), else on the one with the fewest
    /// sessions; it waits its turn there behind session steps
    /// ([`Queue`]) and its budget is capped while sessions share the
    /// worker ([`Queue::slice_ms`]).
    pub async fn call_any(&self, body: request::Body) -> Reply {
        let slot = self
            .least_loaded(|s| {
                let (sessions, one_shots) = s.load();
                (sessions > 0, one_shots, sessions)
            })
            .ok_or_else(|| WorkerError::Gone("no solver worker is available".into()))?;
        self.call(&slot, None, Lane::OneShot, body).await
    }

    fn least_loaded<K: Ord>(&self, load: impl Fn(&Slot) -> K) -> Option<Arc<Slot>> {
        self.slots
            .iter()
            .filter(|s| lock(&s.live).is_some())
            .min_by_key(|s| (load(s), s.index))
            .cloned()
    }

    /// Queues `body` for `slot`'s worker (of `generation`, or any) and
    /// waits for the answer. Dropping the future before the request is
    /// sent withdraws it.
    async fn call(
        &self,
        slot: &Slot,
        generation: Option<u64>,
        lane: Lane,
        body: request::Body,
    ) -> Reply {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        {
            let live = lock(&slot.live);
            if live
                .as_ref()
                .filter(|l| generation.is_none_or(|g| g == l.generation))
                .is_none()
            {
                return Err(gone(slot));
            }
        }
        let preempt = {
            let mut q = lock(&slot.queue);
            let step = matches!(body, request::Body::Step(_));
            q.push(id, lane, generation, body, tx, Instant::now());
            q.preempted_by(lane, step)
        };
        if let Some(running) = preempt {
            self.cancel_running(slot, |r| r.id == running);
        }
        self.pump(slot);
        // One-shot work whose caller goes stops solving at once; a session's
        // step runs on (its late result is the next step's warm start) until
        // the session itself goes ([`Pin`]'s drop).
        let mut cancel = CancelUnanswered {
            pool: self,
            slot,
            id: (lane == Lane::OneShot).then_some(id),
        };
        let reply = match rx.await {
            Ok(reply) => reply,
            Err(_) => Err(WorkerError::Gone(format!(
                "solver worker {} died before answering",
                slot.index
            ))),
        };
        cancel.id = None;
        reply
    }

    /// Asks `slot`'s worker to stop the request it runs at its solver's
    /// next iteration, if that request is `which` (the request then answers
    /// as a deadline cut, and the worker takes the next one).
    fn cancel_running(&self, slot: &Slot, which: impl Fn(&Running) -> bool) {
        let q = lock(&slot.queue);
        let Some(id) = q.running.as_ref().filter(|r| which(r)).map(|r| r.id) else {
            return;
        };
        if let Some(l) = lock(&slot.live).as_ref() {
            tracing::debug!(
                worker = slot.index,
                request = id,
                "cancelling a running request"
            );
            let _ = l.tx.send(wire::frame(&wire::Request {
                id: 0,
                body: Some(request::Body::Cancel(wire::Cancel { id })),
            }));
        }
    }

    /// Sends `slot`'s next queued request if its worker is free.
    fn pump(&self, slot: &Slot) {
        let mut q = lock(&slot.queue);
        while let Some(job) = q.next() {
            let Job {
                id,
                lane,
                step,
                generation,
                mut body,
                reply,
                ..
            } = job;
            let mut live = lock(&slot.live);
            let Some(l) = live
                .as_mut()
                .filter(|l| generation.is_none_or(|g| g == l.generation))
            else {
                let _ = reply.send(Err(gone(slot)));
                continue;
            };
            let slice = q.slice_ms(lane);
            if let Some(slice) = slice {
                cut_to_slice(&mut body, slice);
            }
            let budget = match &body {
                request::Body::Plan(p) => {
                    Some(Duration::from_secs_f64(p.budget_ms.clamp(0.0, 1e7) / 1e3))
                }
                _ => None,
            };
            let frame = wire::frame(&wire::Request {
                id,
                body: Some(body),
            });
            if l.tx.send(frame).is_err() {
                let _ = reply.send(Err(WorkerError::Gone(format!(
                    "solver worker {} is not reachable",
                    slot.index
                ))));
                continue;
            }
            l.pending.insert(id, reply);
            q.started(id, lane, step, budget, slice.is_some(), Instant::now());
        }
    }

    /// Sends `body` at once, outside the queue (the start-up ping), and
    /// waits for its answer.
    async fn call_now(&self, slot: &Slot, generation: u64, body: request::Body) -> Reply {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        {
            let mut live = lock(&slot.live);
            let Some(l) = live.as_mut().filter(|l| l.generation == generation) else {
                return Err(gone(slot));
            };
            let frame = wire::frame(&wire::Request {
                id,
                body: Some(body),
            });
            if l.tx.send(frame).is_err() {
                return Err(gone(slot));
            }
            l.pending.insert(id, tx);
        }
        rx.await.unwrap_or_else(|_| Err(gone(slot)))
    }

    fn send_only(&self, slot: &Slot, generation: u64, body: request::Body) {
        if let Some(l) = lock(&slot.live)
            .as_ref()
            .filter(|l| l.generation == generation)
        {
            let id = self.next_id.fetch_add(1, Ordering::Relaxed);
            let _ = l.tx.send(wire::frame(&wire::Request {
                id,
                body: Some(body),
            }));
        }
    }

    /// Stops every worker: closes their stdin, then kills what has not
    /// exited within `grace`.
    pub async fn shutdown(&self, grace: Duration) {
        self.shutting_down.store(true, Ordering::SeqCst);
        let _ = self.shutdown.send(true);
        let handles = std::mem::take(&mut *lock(&self.supervisors));
        let deadline = tokio::time::Instant::now() + grace;
        for h in handles {
            let abort = h.abort_handle();
            if tokio::time::timeout_at(deadline, h).await.is_err() {
                abort.abort();
            }
        }
    }
}

fn gone(slot: &Slot) -> WorkerError {
    WorkerError::Gone(format!(
        "solver worker {} died; this session's controller was lost",
        slot.index
    ))
}

fn unexpected(body: &response::Body) -> WorkerError {
    WorkerError::Failed {
        kind: wire::FailureKind::Internal,
        message: format!("unexpected worker answer: {body:?}"),
    }
}

pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Nice value of the solver workers: below the front's (0, or
/// [`FRONT_NICE`]), so that on a loaded machine the front's replies, its
/// fallbacks at a step's budget above all, do not wait behind the solves.
/// Beside a CPU hog on both cores (tests/hostile.rs, FREEPUSH_TEST_HOG=1,
/// front at -5): workers at 0 let replies leave up to 237 ms after receipt
/// (20 misses of 480), at 2 within 50.7 ms (11 misses); one run each.
pub const WORKER_NICE: libc::c_int = 2;

/// Nice value the front's threads are raised to when the process may (it
/// needs `CAP_SYS_NICE`; without it they stay at 0): a reply due at its
/// budget then goes before busy neighbours' work. Beside a CPU hog on both
/// cores the front sent fallbacks up to 15 ms past their budget at nice 0.
pub const FRONT_NICE: libc::c_int = -5;

/// Raises every thread of this (the front) process to [`FRONT_NICE`], best
/// effort (Linux: a nice value is per thread); true if it was allowed.
pub fn raise_front_priority() -> bool {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return false;
    };
    let mut raised = true;
    for t in tasks.flatten() {
        if let Some(tid) = t
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<libc::id_t>().ok())
        {
            // SAFETY: setpriority on a thread of this process.
            raised &= unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, FRONT_NICE) } == 0;
        }
    }
    raised
}

/// Starts a worker; `first` is the slot's first one. Only the first
/// seeds templates: a restarted worker would keep the sessions pinned to
/// it waiting for its seeding.
fn spawn_worker(pool: &Pool, slot: &Slot, first: bool) -> std::io::Result<Child> {
    let mut cmd = Command::new(&pool.exe);
    cmd.arg("worker")
        .env(WORKER_INDEX_ENV, slot.index.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true);
    for (k, v) in &pool.worker_env {
        cmd.env(k, v);
    }
    if !first {
        cmd.env(WORKER_SEED_ENV, "0");
    }
    // SAFETY: setpriority is async-signal-safe; nothing else runs between
    // fork and exec. Best effort: a failure leaves the front's nice value.
    unsafe {
        cmd.pre_exec(|| {
            libc::setpriority(libc::PRIO_PROCESS, 0, WORKER_NICE);
            Ok(())
        });
    }
    cmd.spawn()
}

/// Runs one slot: spawn, serve until the process dies, fail what it had,
/// respawn (with a back-off when it dies young); on shutdown close its
/// stdin and reap it.
async fn supervise(
    pool: Arc<Pool>,
    slot: Arc<Slot>,
    mut ready: Option<oneshot::Sender<Result<(), String>>>,
) {
    let mut generation = 0u64;
    let mut backoff = Duration::from_millis(100);
    let mut shutdown = pool.shutdown.subscribe();
    loop {
        if pool.shutting_down.load(Ordering::SeqCst) {
            break;
        }
        generation += 1;
        let mut child = match spawn_worker(&pool, &slot, generation == 1) {
            Ok(c) => c,
            Err(e) => {
                tracing::error!(worker = slot.index, error = %e, "cannot start a solver worker");
                if let Some(r) = ready.take() {
                    let _ = r.send(Err(e.to_string()));
                    return;
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        let pid = child.id().unwrap_or(0);
        let started = Instant::now();
        let mut stdin = child.stdin.take().expect("piped stdin");
        let mut stdout = tokio::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        let (tx, mut rx) = mpsc::unbounded_channel::<Vec<u8>>();
        *lock(&slot.live) = Some(Live {
            generation,
            pid,
            tx,
            pending: HashMap::new(),
        });
        let writer = tokio::spawn(async move {
            while let Some(frame) = rx.recv().await {
                if stdin.write_all(&frame).await.is_err() || stdin.flush().await.is_err() {
                    break;
                }
            }
            // Dropping stdin closes the pipe: the worker exits.
        });
        let reader_slot = slot.clone();
        let reader_pool = pool.clone();
        let mut reader = tokio::spawn(async move {
            loop {
                match wire::read_frame(&mut stdout).await {
                    Ok(Some(body)) => {
                        let Ok(resp) = wire::Response::decode(body.as_slice()) else {
                            return "sent an undecodable frame".to_string();
                        };
                        let waiter = lock(&reader_slot.live)
                            .as_mut()
                            .and_then(|l| l.pending.remove(&resp.id));
                        if let Some(w) = waiter {
                            let reply = match resp.body {
                                Some(response::Body::Error(f)) => Err(WorkerError::Failed {
                                    kind: wire::FailureKind::try_from(f.kind)
                                        .unwrap_or(wire::FailureKind::Internal),
                                    message: f.message,
                                }),
                                Some(b) => Ok(b),
                                None => Err(WorkerError::Failed {
                                    kind: wire::FailureKind::Internal,
                                    message: "empty worker answer".into(),
                                }),
                            };
                            let _ = w.send(reply);
                        }
                        let done = lock(&reader_slot.queue).finished(resp.id, Instant::now());
                        if let Some(per_interval) = done {
                            if let Some((solver, ms)) = per_interval {
                                lock(&reader_pool.interval_costs).observe(solver, ms);
                            }
                            reader_pool.pump(&reader_slot);
                        }
                    }
                    Ok(None) => return "closed its output".to_string(),
                    Err(e) => return format!("output failed: {e}"),
                }
            }
        });
        // Start-up check.
        if let Some(r) = ready.take() {
            let ping = pool
                .call_now(
                    &slot,
                    generation,
                    request::Body::Ping(wire::Ping { payload: vec![] }),
                )
                .await;
            let ok = matches!(ping, Ok(response::Body::Pong(_)));
            let _ = r.send(if ok {
                Ok(())
            } else {
                Err(format!("did not answer its start-up ping: {ping:?}"))
            });
        }
        tracing::info!(
            worker = slot.index,
            pid,
            generation,
            "solver worker running"
        );
        // Work queued while the slot had no process.
        pool.pump(&slot);

        let mut shutting_down = false;
        let why = tokio::select! {
            r = &mut reader => r.unwrap_or_else(|e| format!("reader failed: {e}")),
            _ = shutdown.wait_for(|s| *s) => { shutting_down = true; String::new() }
        };
        // No more requests for this generation; fail what it still had.
        let pending = lock(&slot.live)
            .take()
            .map(|l| l.pending)
            .unwrap_or_default();
        // What was queued for it fails with it (`pump` finds no process).
        lock(&slot.queue).reset();
        pool.pump(&slot);
        if shutting_down {
            slot.died
                .send_replace((generation, "the server is shutting down".into()));
            // The writer ends when the channel's sender (in `Live`) is gone,
            // closing the worker's stdin.
            let _ = writer.await;
            reader.abort();
            match tokio::time::timeout(Duration::from_secs(2), child.wait()).await {
                Ok(_) => {}
                Err(_) => {
                    let _ = child.kill().await;
                }
            }
            for (_, w) in pending {
                let _ = w.send(Err(WorkerError::Gone("the server is shutting down".into())));
            }
            tracing::debug!(worker = slot.index, pid, "solver worker stopped");
            break;
        }
        writer.abort();
        let status = match tokio::time::timeout(Duration::from_secs(2), child.wait()).await {
            Ok(Ok(s)) => s.to_string(),
            Ok(Err(e)) => e.to_string(),
            Err(_) => {
                let _ = child.kill().await;
                "killed after it stopped answering".to_string()
            }
        };
        let message = format!(
            "solver worker {} (pid {pid}) died ({why}; {status}); this session's controller was lost",
            slot.index
        );
        slot.died.send_replace((generation, message.clone()));
        tracing::error!(
            worker = slot.index,
            pid,
            lost_requests = pending.len(),
            "{message}; restarting it"
        );
        for (_, w) in pending {
            let _ = w.send(Err(WorkerError::Gone(message.clone())));
        }
        pool.stats.worker_restarted();
        if pool.shutting_down.load(Ordering::SeqCst) {
            break;
        }
        if started.elapsed() < Duration::from_secs(2) {
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(Duration::from_secs(5));
        } else {
            backoff = Duration::from_millis(100);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load() -> SessionLoad {
        SessionLoad::new(Instant::now(), 50, 0.1, LinearSolver::Mumps)
    }

    fn step(session: u64) -> request::Body {
        request::Body::Step(wire::Step {
            session,
            ..Default::default()
        })
    }

    fn open(session: u64) -> request::Body {
        request::Body::Open(wire::Open {
            session,
            ..Default::default()
        })
    }

    fn plan(deadline_ms: f64) -> request::Body {
        request::Body::Plan(wire::PlanCall {
            budget_ms: deadline_ms,
            ..Default::default()
        })
    }

    /// A queue on a clock of its own; the receivers stand for the waiting callers.
    struct Sim {
        q: Queue,
        now: Instant,
        callers: Vec<oneshot::Receiver<Reply>>,
    }

    impl Sim {
        fn new(sessions: &[(u64, f64)]) -> Self {
            let mut q = Queue::default();
            for &(s, budget) in sessions {
                q.open(s, budget, load());
            }
            Sim {
                q,
                now: Instant::now(),
                callers: Vec::new(),
            }
        }

        fn push(&mut self, id: u64, lane: Lane, body: request::Body) {
            let (tx, rx) = oneshot::channel();
            self.q.push(id, lane, None, body, tx, self.now);
            self.callers.push(rx);
        }

        fn wait(&mut self, ms: u64) {
            self.now += Duration::from_millis(ms);
        }

        /// Runs the next request for `ms` of worker time; its id.
        fn run(&mut self, ms: u64) -> Option<u64> {
            let job = self.q.next()?;
            let sliced = self.q.slice_ms(job.lane).is_some();
            self.q
                .started(job.id, job.lane, job.step, None, sliced, self.now);
            assert!(self.q.next().is_none(), "one request at a time");
            self.wait(ms);
            assert!(self.q.finished(job.id, self.now).is_some());
            Some(job.id)
        }
    }

    /// Session `s` floods: `rounds` steps of `ms`, each asked for at once.
    fn flood(sim: &mut Sim, s: u64, rounds: u64, ms: u64) {
        for k in 0..rounds {
            sim.push(s * 1000 + k, Lane::Session(s), step(s));
            sim.run(ms);
        }
    }

    #[test]
    fn a_robot_goes_before_the_sessions_keeping_the_worker_busy() {
        let mut sim = Sim::new(&[(1, 50.0), (2, 50.0), (3, 50.0), (4, 50.0)]);
        // Session 4 is a robot: a step, then most of a period of nothing.
        for k in 0..3 {
            sim.push(400 + k, Lane::Session(4), step(4));
            sim.run(3);
            sim.wait(97);
        }
        // Sessions 1..=3 flood: each asks for its next step as soon as the
        // last one is answered, so each always has one waiting.
        for s in 1..=3 {
            sim.push(s * 100, Lane::Session(s), step(s));
        }
        for k in 1..=9 {
            let id = sim.run(40).unwrap();
            let s = id / 100;
            sim.push(s * 100 + k, Lane::Session(s), step(s));
        }
        // The robot's step arrives behind three waiting ones: it goes next.
        sim.push(499, Lane::Session(4), step(4));
        assert_eq!(sim.run(3), Some(499));
        // The busy ones then take turns in arrival order.
        let rest: Vec<_> = (0..3)
            .filter_map(|_| sim.run(40).map(|id| id / 100))
            .collect();
        assert_eq!(rest, vec![1, 2, 3]);
    }

    /// Starts the next request (with its slice as the pump decides) and
    /// leaves it running; its id.
    fn start(sim: &mut Sim) -> u64 {
        let job = sim.q.next().unwrap();
        let sliced = sim.q.slice_ms(job.lane).is_some();
        sim.q
            .started(job.id, job.lane, job.step, None, sliced, sim.now);
        job.id
    }

    #[test]
    fn a_robot_s_step_stops_sliced_work_and_nothing_else() {
        let mut sim = Sim::new(&[(1, 50.0), (2, 50.0), (3, 50.0)]);
        // Session 4 is a robot at 10 Hz, session 1 floods.
        sim.q.open(4, 50.0, load());
        for k in 0..3 {
            sim.push(400 + k, Lane::Session(4), step(4));
            sim.run(3);
            sim.wait(97);
        }
        flood(&mut sim, 1, 4, 2);
        // A flooder's step is sliced on this shared worker: the robot's
        // step stops it.
        sim.push(1999, Lane::Session(1), step(1));
        assert_eq!(start(&mut sim), 1999);
        sim.push(499, Lane::Session(4), step(4));
        assert_eq!(sim.q.preempted_by(Lane::Session(4), true), Some(1999));
        // The flooder's own next step, or another's Open, stops nothing.
        assert_eq!(sim.q.preempted_by(Lane::Session(1), true), None);
        assert_eq!(sim.q.preempted_by(Lane::Session(2), false), None);
        assert!(sim.q.finished(1999, sim.now).is_some());
        assert_eq!(sim.run(3), Some(499));
        // A Plan on a worker with sessions is sliced: stopped too.
        sim.push(7, Lane::OneShot, plan(10_000.0));
        assert_eq!(start(&mut sim), 7);
        assert_eq!(sim.q.preempted_by(Lane::Session(4), true), Some(7));
        assert!(sim.q.finished(7, sim.now).is_some());
        // A newcomer's first (cold) step is not stopped for a running
        // robot (stopping it cost every robot of a fleet starting together
        // a missed first step: docs/decisions/preemption.md)...
        sim.wait(100);
        sim.push(200, Lane::Session(2), step(2));
        assert_eq!(start(&mut sim), 200);
        assert_eq!(sim.q.preempted_by(Lane::Session(4), true), None);
        assert!(sim.q.finished(200, sim.now).is_some());
        // ...nor is a robot's later step (not sliced: session 2 does not
        // flood).
        sim.wait(100);
        sim.push(201, Lane::Session(2), step(2));
        assert_eq!(start(&mut sim), 201);
        assert_eq!(sim.q.preempted_by(Lane::Session(4), true), None);
        assert!(sim.q.finished(201, sim.now).is_some());
        // A Plan alone on a worker without sessions keeps its budget.
        let mut alone = Sim::new(&[]);
        alone.push(8, Lane::OneShot, plan(10_000.0));
        assert_eq!(start(&mut alone), 8);
        assert_eq!(alone.q.preempted_by(Lane::Session(4), true), None);
    }

    #[test]
    fn robots_are_served_in_arrival_order_whatever_their_steps_cost() {
        let mut sim = Sim::new(&[(1, 50.0), (2, 50.0), (3, 50.0)]);
        // A 45 ms cold step, then robots at 10 Hz.
        sim.push(1, Lane::Session(1), step(1));
        sim.run(45);
        sim.wait(55);
        for (id, s) in [(2, 1), (3, 2), (4, 3)] {
            sim.push(id, Lane::Session(s), step(s));
        }
        let order: Vec<_> = (0..3).filter_map(|_| sim.run(4)).collect();
        assert_eq!(order, vec![2, 3, 4]);
    }

    #[test]
    fn requests_whose_caller_left_are_dropped_unsent() {
        let mut sim = Sim::new(&[(1, 50.0), (2, 50.0)]);
        sim.push(1, Lane::Session(1), step(1));
        sim.push(2, Lane::Session(2), step(2));
        sim.push(3, Lane::OneShot, plan(50.0));
        sim.callers.remove(0); // the first caller leaves
        sim.push(4, Lane::Session(1), step(1));
        sim.q.close(1);
        let mut sent = Vec::new();
        while let Some(id) = sim.run(1) {
            sent.push(id);
        }
        assert_eq!(sent, vec![2, 3]);
        assert_eq!(sim.q.sessions(), 1);
    }

    #[test]
    fn plans_and_opens_wait_behind_robots_but_not_behind_busy_sessions() {
        let mut sim = Sim::new(&[(1, 50.0), (2, 50.0), (3, 50.0)]);
        sim.push(1, Lane::OneShot, plan(10_000.0));
        sim.push(2, Lane::Session(3), open(3));
        sim.push(3, Lane::Session(1), step(1));
        // The robot's step first, though it came last.
        assert_eq!(sim.run(5), Some(3));
        assert_eq!(sim.run(25), Some(1));
        assert_eq!(sim.run(2), Some(2));
        assert_eq!(sim.q.one_shots(), 0);
        // Session 2 keeps the worker busy: a Plan goes before its next step.
        flood(&mut sim, 2, 3, 30);
        sim.push(30, Lane::Session(2), step(2));
        sim.push(31, Lane::OneShot, plan(10_000.0));
        assert_eq!(sim.q.one_shots(), 1);
        assert_eq!(sim.run(25), Some(31));
        assert_eq!(sim.run(5), Some(30));
    }

    #[test]
    fn plans_on_a_worker_with_sessions_get_half_the_tightest_budget() {
        let mut q = Queue::default();
        assert_eq!(q.slice_ms(Lane::OneShot), None);
        q.open(1, 50.0, load());
        q.open(2, 400.0, load());
        assert_eq!(q.slice_ms(Lane::OneShot), Some(25.0));
        // A tiny budget does not make the slices tinier than the floor.
        q.open(3, 1.0, load());
        assert_eq!(q.slice_ms(Lane::OneShot), Some(MIN_SLICE_MS));
        q.close(3);
        let mut body = plan(10_000.0);
        cut_to_slice(&mut body, q.slice_ms(Lane::OneShot).unwrap());
        let request::Body::Plan(p) = &body else {
            unreachable!()
        };
        assert_eq!(p.budget_ms, 25.0);
        // A shorter budget stays.
        let mut body = plan(10.0);
        cut_to_slice(&mut body, 25.0);
        let request::Body::Plan(p) = &body else {
            unreachable!()
        };
        assert_eq!(p.budget_ms, 10.0);
    }

    #[test]
    fn only_a_busy_session_on_a_shared_worker_has_its_steps_cut() {
        let mut sim = Sim::new(&[(1, 50.0)]);
        // Alone on the worker: never cut, however busy.
        flood(&mut sim, 1, 5, 40);
        assert!(sim.q.busy(Lane::Session(1)));
        assert_eq!(sim.q.slice_ms(Lane::Session(1)), None);
        // A robot arrives: its first (cold) step is not cut, nor are its
        // later ones; the busy session's are, to half the robot's budget.
        sim.q.open(2, 50.0, load());
        assert_eq!(sim.q.slice_ms(Lane::Session(2)), None);
        for k in 0..3 {
            sim.push(200 + k, Lane::Session(2), step(2));
            sim.run(40);
            sim.wait(60);
            assert_eq!(sim.q.slice_ms(Lane::Session(2)), None);
        }
        assert_eq!(sim.q.slice_ms(Lane::Session(1)), Some(25.0));
        // Once it leaves time between its steps it is not cut any more.
        for k in 0..3 {
            sim.push(10 + k, Lane::Session(1), step(1));
            sim.run(40);
            sim.wait(100);
        }
        assert_eq!(sim.q.slice_ms(Lane::Session(1)), None);
        // A cut step ends within the slice.
        let mut body = step(1);
        let before = wire::monotonic_ns();
        cut_to_slice(&mut body, 25.0);
        let request::Body::Step(s) = &body else {
            unreachable!()
        };
        let left = s.deadline_monotonic_ns - before;
        assert!((25_000_000..26_000_000).contains(&left), "{left}");
    }

    #[test]
    fn the_queue_books_the_workers_busy_time_and_each_sessions_demand() {
        let mut sim = Sim::new(&[(1, 50.0), (2, 50.0)]);
        let opened = sim.now;
        // Session 1 steps at 10 Hz, 5 ms a step, for 3 s; session 2 is idle.
        for k in 0..30 {
            sim.push(100 + k, Lane::Session(1), step(1));
            sim.run(5);
            sim.wait(95);
        }
        // A Plan of 20 ms: the worker's, no session's.
        sim.push(7, Lane::OneShot, plan(100.0));
        sim.run(20);
        let now = sim.now;
        let busy = sim.q.utilisation(now);
        // Over the whole window, although the worker is younger.
        assert!((busy - (30.0 * 5.0 + 20.0) / 5000.0).abs() < 1e-3, "{busy}");
        // The session's over its 3.02 s so far: rate x step time.
        let mut cost = IntervalCosts::default();
        cost.set(LinearSolver::Mumps, 0.1);
        let (d1, measured) = sim.q.session_demand(1, now, cost).unwrap();
        assert!(measured);
        assert!((d1 - 150.0 / 3020.0).abs() < 1e-3, "{d1}");
        // The idle one counts its prior, by the server's cost of the moment.
        let (d2, measured) = sim.q.session_demand(2, now, cost).unwrap();
        assert!(!measured);
        assert_eq!(d2, capacity::prior_demand(50, 0.1, Some(0.1)));
        assert!((sim.q.demand(now, cost) - d1 - d2).abs() < 1e-12);
        assert!(now.duration_since(opened) < capacity::WINDOW);
        // Closed: its demand leaves the worker's.
        sim.q.close(1);
        assert_eq!(sim.q.demand(now, cost), d2);
    }

    #[test]
    fn a_running_plan_tells_how_long_it_may_hold_the_worker() {
        let mut sim = Sim::new(&[]);
        sim.push(1, Lane::OneShot, plan(10_000.0));
        let job = sim.q.next().unwrap();
        assert_eq!(sim.q.one_shot_until(), None);
        sim.q.started(
            job.id,
            job.lane,
            job.step,
            Some(Duration::from_secs(10)),
            false,
            sim.now,
        );
        assert_eq!(
            sim.q.one_shot_until(),
            Some(sim.now + Duration::from_secs(10))
        );
        assert!(sim.q.finished(1, sim.now).is_some());
        assert_eq!(sim.q.one_shot_until(), None);
    }
}
