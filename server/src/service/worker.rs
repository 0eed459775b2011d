//! The solver worker process (`freepush-server worker`): owns the
//! controllers of the sessions pinned to it and runs their steps one at a
//! time, answering the front process over stdin/stdout
//! ([`super::protocol`]). It exits when its stdin closes.
//!
//! Ipopt is not thread-safe (the FFI crate serialises solves per process),
//! so the front runs several of these to use several cores.

use std::collections::HashMap;
use std::collections::VecDeque;
use std::io::{BufReader, BufWriter, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use freepush_proto::v1 as pb;
use prost::Message;

use super::protocol::{self as wire, request, response, FailureKind};
use crate::cli::CliError;
use crate::controller::{Command, CommandSource, Controller, StepOutput};
use crate::template::Templates;
use crate::Config;
use freepush_config::{BoxPath, PathStatus, SessionSettings};

use super::convert;

/// Env var the front sets to tell a worker its index (for logs).
pub const WORKER_INDEX_ENV: &str = "FREEPUSH_WORKER_INDEX";
/// Whether the worker seeds the default configuration's templates at
/// start-up (`1`, the server's default) or not (`0`; also when unset).
pub const WORKER_SEED_ENV: &str = "FREEPUSH_WORKER_SEED_TEMPLATES";

#[derive(Default)]
struct Worker {
    sessions: HashMap<u64, Controller>,
    /// Per session, the commands its fallback gives next (the rest of the
    /// plan it would replay; [`wire::StepResult::ahead`]).
    ahead: HashMap<u64, VecDeque<[f64; 2]>>,
    /// Cold-start templates per configuration, shared by its sessions
    /// (the most recently opened configuration last).
    templates: Vec<(Config, Arc<Mutex<Templates>>)>,
}

/// Configurations whose templates a worker keeps (about 1 MB each at most).
const TEMPLATE_CONFIGS: usize = 8;

/// The configuration as far as its OCP's solutions go: the deadline
/// changes when a solve stops, not what it converges to, and the delay
/// only which state it starts from.
fn solution_config(config: &Config) -> Config {
    let mut c = config.clone();
    c.mpc.deadline_ms = 0.0;
    c.mpc.delay_periods = 0;
    c.mpc.estimate_delay = true;
    c
}

fn failure(kind: FailureKind, message: impl Into<String>) -> wire::Failure {
    wire::Failure {
        kind: kind as i32,
        message: message.into(),
    }
}

/// A checked domain value the front sent ([`freepush_config::to_wire`]);
/// bytes that do not read are a protocol error, not a user's.
fn decode<T: serde::de::DeserializeOwned>(what: &str, bytes: &[u8]) -> Result<T, wire::Failure> {
    freepush_config::from_wire(bytes)
        .map_err(|e| failure(FailureKind::Internal, format!("undecodable {what}: {e}")))
}

fn vector<const N: usize>(what: &str, v: &[f64]) -> Result<[f64; N], wire::Failure> {
    <[f64; N]>::try_from(v).map_err(|_| {
        failure(
            FailureKind::Internal,
            format!("{what}: expected {N} values, got {}", v.len()),
        )
    })
}

fn step_result(out: &StepOutput, include_plan: bool) -> wire::StepResult {
    wire::StepResult {
        v: out.command.v,
        omega: out.command.omega,
        source: convert::command_source(out.source) as i32,
        // A goal given up is answered without a solve.
        status: if out.miss.is_some() {
            pb::SolveStatus::Unspecified
        } else {
            convert::solve_status(out.status)
        } as i32,
        iterations: out.iterations,
        solves: out.solves,
        solve_time_ns: u64::try_from(out.solve_time.as_nanos()).unwrap_or(u64::MAX),
        deadline_missed: out.deadline_missed,
        cost: out.cost,
        push_force: out.plan.push_force.first().copied().unwrap_or(0.0),
        adjustments: out
            .adjustments
            .iter()
            .map(|a| wire::Adjustment {
                field: a.field.to_string(),
                measured: a.measured,
                used: a.used,
            })
            .collect(),
        plan: include_plan.then(|| convert::trajectory(&out.plan)),
        handle_time_ns: 0,
        stalled: out.stalled,
        rerouted: out.rerouted,
        miss: out.miss.map_or(pb::MissReason::None, convert::miss_reason) as i32,
        reroutes: out.reroutes,
        reroute_travel: out.reroute_travel,
        friction_mu_estimate: out.friction_mu.unwrap_or(0.0),
        delay_periods: out.delay_periods as u32,
        ahead: Vec::new(),
        cpu_time_ns: 0,
    }
}

impl Worker {
    /// Seeds the templates of the default configuration, which sessions
    /// that open with it then share ([`Controller::seed`]). A failure only
    /// costs the seeding: it is logged.
    fn seed_default_templates(&mut self, index: &str) {
        let config = Config::default();
        let started = Instant::now();
        let templates = Arc::<Mutex<Templates>>::default();
        match Controller::seed(&config, templates.clone()) {
            Ok(kept) => {
                self.templates.push((solution_config(&config), templates));
                tracing::info!(
                    worker = %index,
                    kept,
                    took_ms = started.elapsed().as_secs_f64() * 1e3,
                    "seeded the default configuration's cold-start templates"
                );
            }
            Err(e) => tracing::warn!(worker = %index, error = %e, "seeding templates failed"),
        }
    }

    fn handle(&mut self, body: request::Body) -> Option<response::Body> {
        match body {
            request::Body::Ping(p) => Some(response::Body::Pong(p)),
            request::Body::Close(c) => {
                self.sessions.remove(&c.session);
                self.ahead.remove(&c.session);
                None
            }
            request::Body::Open(o) => Some(self.open(o).unwrap_or_else(response::Body::Error)),
            request::Body::Step(s) => Some(self.step(s).unwrap_or_else(response::Body::Error)),
            request::Body::Plan(p) => Some(plan(p).unwrap_or_else(response::Body::Error)),
            // Handled by the reader (`CancelGate`); one that gets here has
            // nothing left to stop.
            request::Body::Cancel(_) => None,
        }
    }

    /// The answer to a step of `session` that gave `out`, with the commands
    /// its fallback gives next: the rest of a new plan (the controller
    /// replays `states[k + 1]` at its k-th step without one), one fewer
    /// after a replayed step, none after a stop.
    fn stepped(&mut self, session: u64, out: &StepOutput, include_plan: bool) -> response::Body {
        use freepush_model::state::ix;
        let ahead = self.ahead.entry(session).or_default();
        match out.source {
            CommandSource::Plan => {
                *ahead = out
                    .plan
                    .states
                    .iter()
                    .skip(2)
                    .map(|x| [x[ix::V], x[ix::OMEGA]])
                    .collect();
            }
            CommandSource::PreviousPlan => {
                ahead.pop_front();
            }
            CommandSource::Stop => ahead.clear(),
        }
        let mut r = step_result(out, include_plan);
        r.ahead = ahead.iter().flatten().copied().collect();
        response::Body::Stepped(r)
    }

    fn open(&mut self, o: wire::Open) -> Result<response::Body, wire::Failure> {
        let config: Config = decode("configuration", &o.config)?;
        let settings: SessionSettings = decode("session settings", &o.settings)?;
        let key = solution_config(&config);
        let mut controller = Controller::new(config).map_err(|e| {
            failure(
                FailureKind::Internal,
                format!("creating the controller: {e}"),
            )
        })?;
        controller.set_session(&settings);
        if let Some(i) = self.templates.iter().position(|(c, _)| *c == key) {
            controller.share_templates(self.templates.remove(i).1);
        } else if self.templates.len() == TEMPLATE_CONFIGS {
            self.templates.remove(0);
        }
        self.templates.push((key, controller.templates_handle()));
        self.sessions.insert(o.session, controller);
        Ok(response::Body::Opened(wire::Opened {
            pid: std::process::id(),
        }))
    }

    fn step(&mut self, s: wire::Step) -> Result<response::Body, wire::Failure> {
        let state = vector::<9>("state", &s.state)?;
        let goal = vector::<3>("goal", &s.goal)?;
        let controller = self.sessions.get_mut(&s.session).ok_or_else(|| {
            failure(
                FailureKind::UnknownSession,
                format!("session {} is not open on this worker", s.session),
            )
        })?;
        if !s.path.is_empty() {
            let path: BoxPath = decode("path", &s.path)?;
            controller.set_path(Some(Arc::new(path)));
        }
        if s.path_status.is_some() && controller.path().is_none() {
            return Err(failure(
                FailureKind::Internal,
                "a path step for a session without a path",
            ));
        }
        if !s.in_flight.len().is_multiple_of(2) {
            return Err(failure(
                FailureKind::Internal,
                "in_flight holds [v, omega] pairs",
            ));
        }
        if !s.contiguous {
            controller.forget_delay_history();
        }
        if !s.in_flight.is_empty() {
            let sent: Vec<Command> = s
                .in_flight
                .chunks_exact(2)
                .map(|c| Command {
                    v: c[0],
                    omega: c[1],
                })
                .collect();
            controller.set_in_flight(&sent);
        }
        let mut late = false;
        if s.deadline_monotonic_ns > 0 {
            // What is left of the budget after the queue. A step that is
            // already (nearly) late answers at once with the fallback instead
            // of adding to the delay and degrading the warm start.
            let left_ns = s.deadline_monotonic_ns.saturating_sub(wire::monotonic_ns());
            let left_ms = left_ns as f64 / 1e6;
            late = left_ms < MIN_STEP_BUDGET_MS;
            if !late {
                controller
                    .set_deadline_ms(left_ms)
                    .map_err(|e| failure(FailureKind::Internal, format!("deadline: {e}")))?;
            }
        }
        if late {
            let out = controller.skip(&state);
            return Ok(self.stepped(s.session, &out, s.include_plan));
        }
        let path_status = s.path_status.as_ref().map(PathStatus::from);
        let stepped = catch_unwind(AssertUnwindSafe(|| {
            if let Some(status) = path_status {
                controller.step_path(&state, status)
            } else {
                controller.step(&state, goal)
            }
        }));
        match stepped {
            Ok(Ok(out)) => Ok(self.stepped(s.session, &out, s.include_plan)),
            Ok(Err(e)) => Err(failure(FailureKind::Internal, format!("controller: {e}"))),
            Err(panic) => {
                // Whatever state the panic left the controller in, it is not
                // to be trusted again.
                self.sessions.remove(&s.session);
                Err(failure(
                    FailureKind::Internal,
                    format!("controller panicked: {}", panic_message(&panic)),
                ))
            }
        }
    }
}

/// Below this much budget left, a step is answered without solving, ms
/// (a warm solve needs a few).
const MIN_STEP_BUDGET_MS: f64 = 2.0;

fn plan(p: wire::PlanCall) -> Result<response::Body, wire::Failure> {
    let mut config: Config = decode("configuration", &p.config)?;
    config.mpc.deadline_ms = p.budget_ms;
    let state = vector::<9>("state", &p.state)?;
    let goal = vector::<3>("goal", &p.goal)?;
    let mut controller = Controller::new(config).map_err(|e| {
        failure(
            FailureKind::Internal,
            format!("creating the controller: {e}"),
        )
    })?;
    let out = controller
        .step(&state, goal)
        .map_err(|e| failure(FailureKind::Internal, format!("controller: {e}")))?;
    Ok(response::Body::Stepped(step_result(&out, true)))
}

pub(crate) fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic".to_string()
    }
}

/// Moves the process's stdout to a new descriptor reserved for the
/// protocol and points fd 1 at stderr, so that anything native code prints
/// cannot corrupt the frames.
#[cfg(unix)]
fn protocol_output() -> std::io::Result<std::fs::File> {
    use std::os::fd::FromRawFd;
    std::io::stdout().flush()?;
    // SAFETY: plain descriptor calls on the process's own fds 1 and 2.
    unsafe {
        let fd = libc::fcntl(1, libc::F_DUPFD_CLOEXEC, 3);
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        if libc::dup2(2, 1) < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(std::fs::File::from_raw_fd(fd))
    }
}

#[cfg(unix)]
fn die_with_parent() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl with constant arguments.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
    }
}

/// Which request runs now, and the cancels read for one not started yet;
/// `flag` is what the solver's intermediate callback reads
/// ([`freepush_ipopt::watch_cancel_flag`]).
#[derive(Default)]
struct CancelGate {
    state: Mutex<GateState>,
    flag: Arc<AtomicBool>,
}

#[derive(Default)]
struct GateState {
    running: Option<u64>,
    /// Cancels read before their request started (the front sends one only
    /// after its request, but the request may still be in the channel).
    early: Vec<u64>,
}

impl CancelGate {
    fn lock(&self) -> std::sync::MutexGuard<'_, GateState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The front cancelled request `id`.
    fn cancel(&self, id: u64) {
        let mut s = self.lock();
        if s.running == Some(id) {
            self.flag.store(true, Ordering::Relaxed);
        } else if s.early.len() < 64 {
            s.early.push(id);
        }
    }

    /// Request `id` starts. The front writes one request at a time, so a
    /// cancel read early for another one is for a request already answered.
    fn start(&self, id: u64) {
        let mut s = self.lock();
        let cancelled = s.early.contains(&id);
        s.early.clear();
        s.running = Some(id);
        self.flag.store(cancelled, Ordering::Relaxed);
    }

    fn finish(&self) {
        let mut s = self.lock();
        s.running = None;
        self.flag.store(false, Ordering::Relaxed);
    }
}

/// Reads and decodes the front's requests until stdin closes, handling
/// `Cancel`s at once and passing the rest on.
fn read_requests(
    input: &mut impl std::io::BufRead,
    gate: &CancelGate,
    requests: &std::sync::mpsc::SyncSender<Result<wire::Request, String>>,
) {
    loop {
        let next = match wire::read_frame_sync(input) {
            Ok(Some(body)) => wire::Request::decode(body.as_slice())
                .map_err(|e| format!("worker: undecodable request: {e}")),
            Ok(None) => return,
            Err(e) => Err(format!("worker stdin: {e}")),
        };
        if let Ok(wire::Request {
            body: Some(request::Body::Cancel(c)),
            ..
        }) = &next
        {
            gate.cancel(c.id);
            continue;
        }
        let failed = next.is_err();
        if requests.send(next).is_err() || failed {
            return;
        }
    }
}

/// `freepush-server worker`.
pub fn worker_main() -> Result<(), CliError> {
    super::init_logging_from_env();
    die_with_parent();
    let index = std::env::var(WORKER_INDEX_ENV).unwrap_or_else(|_| "?".into());
    let out = protocol_output().map_err(|e| CliError::Runtime(format!("worker stdout: {e}")))?;
    let mut out = BufWriter::new(out);
    let mut input = BufReader::new(std::io::stdin());
    let mut worker = Worker::default();
    tracing::debug!(worker = %index, pid = std::process::id(), "solver worker started");
    if std::env::var(WORKER_SEED_ENV).is_ok_and(|v| v == "1") {
        worker.seed_default_templates(&index);
    }
    // Requests are read on a thread of their own, so that a `Cancel` for the
    // running one is seen while it solves.
    let gate = Arc::new(CancelGate::default());
    freepush_ipopt::watch_cancel_flag(Some(gate.flag.clone()));
    let (requests, inbox) = std::sync::mpsc::sync_channel::<Result<wire::Request, String>>(16);
    {
        let gate = gate.clone();
        std::thread::Builder::new()
            .name("requests".into())
            .spawn(move || read_requests(&mut input, &gate, &requests))
            .map_err(|e| CliError::Runtime(format!("worker: starting its reader: {e}")))?;
    }
    for req in inbox {
        let req = req.map_err(CliError::Runtime)?;
        let started = Instant::now();
        let cpu_started = wire::thread_cpu_ns();
        let Some(body) = req.body else {
            continue;
        };
        gate.start(req.id);
        let answer = catch_unwind(AssertUnwindSafe(|| worker.handle(body))).unwrap_or_else(|p| {
            Some(response::Body::Error(failure(
                FailureKind::Internal,
                format!("worker panicked: {}", panic_message(&p)),
            )))
        });
        gate.finish();
        let Some(mut answer) = answer else {
            continue;
        };
        if let response::Body::Stepped(s) = &mut answer {
            s.handle_time_ns = u64::try_from(started.elapsed().as_nanos()).unwrap_or(u64::MAX);
            s.cpu_time_ns = wire::thread_cpu_ns().saturating_sub(cpu_started);
        }
        let frame = wire::frame(&wire::Response {
            id: req.id,
            body: Some(answer),
        });
        if out.write_all(&frame).and_then(|()| out.flush()).is_err() {
            break; // the front is gone
        }
    }
    tracing::debug!(worker = %index, sessions = worker.sessions.len(), "solver worker exiting: stdin closed");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::MissRule;

    fn open_msg(session: u64, config: &Config, settings: &SessionSettings) -> wire::Open {
        wire::Open {
            session,
            config: freepush_config::to_wire(config),
            settings: freepush_config::to_wire(settings),
        }
    }

    fn worker(delay_periods: usize) -> Worker {
        let mut w = Worker::default();
        let mut config = Config::default();
        config.mpc.delay_periods = delay_periods;
        // No deadline cuts a solve: the same problem gives the same plan.
        config.mpc.deadline_ms = 10_000.0;
        w.open(open_msg(1, &config, &SessionSettings::default()))
            .unwrap();
        w
    }

    fn command(w: &mut Worker, in_flight: Vec<f64>) -> Result<[f64; 2], wire::Failure> {
        let mut state = vec![0.0; 9];
        state[3] = 0.1; // the robot moving on at 0.1 m/s
        match w.step(wire::Step {
            session: 1,
            state,
            goal: vec![1.5, 0.4, 0.0],
            in_flight,
            ..Default::default()
        })? {
            response::Body::Stepped(r) => Ok([r.v, r.omega]),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_step_plans_from_the_commands_the_session_says_are_in_flight() {
        // With a delay, what is still to be applied changes the plan...
        let stop = command(&mut worker(1), vec![0.0, 0.0]).unwrap();
        let turn = command(&mut worker(1), vec![0.3, 0.5]).unwrap();
        assert_ne!(stop, turn);
        // ...without one, it is not used.
        let a = command(&mut worker(0), vec![0.0, 0.0]).unwrap();
        let b = command(&mut worker(0), vec![0.3, 0.5]).unwrap();
        assert_eq!(a, b);
        let e = command(&mut worker(1), vec![0.3]).unwrap_err();
        assert_eq!(e.kind, FailureKind::Internal as i32, "{e:?}");
    }

    #[test]
    fn sessions_of_the_default_configuration_share_the_seeded_templates() {
        let mut w = Worker::default();
        w.seed_default_templates("test");
        assert_eq!(w.templates.len(), 1);
        let seeded = w.templates[0].1.clone();
        assert!(!seeded.lock().unwrap().is_empty());
        // The default configuration with another deadline is the same
        // problem: it shares them; another horizon gets its own.
        let mut config = Config::default();
        config.mpc.deadline_ms = 80.0;
        let mut other = Config::default();
        other.mpc.horizon = 30;
        for (session, config) in [(1, config), (2, other)] {
            w.open(open_msg(session, &config, &SessionSettings::default()))
                .unwrap();
        }
        assert!(Arc::ptr_eq(&w.sessions[&1].templates_handle(), &seeded));
        assert!(!Arc::ptr_eq(&w.sessions[&2].templates_handle(), &seeded));
    }

    #[test]
    fn a_session_opens_with_its_settings_as_the_front_checked_them() {
        let mut w = Worker::default();
        let settings = SessionSettings {
            goal_tolerance: 0.03,
            on_miss: freepush_config::OnMiss::Stop,
            max_reroute_travel: 2.0,
            ..SessionSettings::default()
        };
        w.open(open_msg(1, &Config::default(), &settings)).unwrap();
        w.open(open_msg(2, &Config::default(), &SessionSettings::default()))
            .unwrap();
        assert_eq!(w.sessions[&1].goal_tolerance(), 0.03);
        assert_eq!(
            w.sessions[&1].miss_rule(),
            MissRule {
                on_miss: freepush_config::OnMiss::Stop,
                max_reroute_travel: 2.0
            }
        );
        let default = SessionSettings::default();
        assert_eq!(w.sessions[&2].goal_tolerance(), default.goal_tolerance);
        assert_eq!(w.sessions[&2].miss_rule(), MissRule::default());
        // Bytes that are not a complete configuration are a protocol error.
        let mut bad = open_msg(3, &Config::default(), &default);
        bad.config = br#"{"mpc": {"horizon": 3}}"#.to_vec();
        let e = w.open(bad).unwrap_err();
        assert_eq!(e.kind, FailureKind::Internal as i32, "{e:?}");
        assert!(e.message.contains("configuration"), "{e:?}");
        assert!(!w.sessions.contains_key(&3));
    }
}
