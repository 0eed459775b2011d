//! How much solver time the sessions take, and whether a new one fits:
//! each worker's busy time over a sliding window ([`BusyWindow`], the
//! utilisation `GetStats` and `/metrics` show), each session's demand
//! (its steps' share of a worker's time, i.e. its step rate times its mean
//! step time, measured the same way; a prior until it is measured), and
//! the admission decision over the workers ([`admit`]).
//!
//! Capacity is `target_utilisation` of each worker (`--target-utilisation`):
//! a session pinned to a worker is served behind the others there, so
//! what has to fit is the demand on the worker it would be pinned to, not
//! only the server's total. A worker without sessions always takes one:
//! alone on a worker, a session waits for nobody.

use std::collections::VecDeque;

use freepush_config::LinearSolver;
use std::time::{Duration, Instant};

/// The window utilisation and demand are measured over.
pub const WINDOW: Duration = Duration::from_secs(5);

/// A session's demand is its prior until it has been open for
/// [`MEASURED_AFTER`] and has taken at least this many steps: before that
/// its rate is not known, and its first (cold) step weighs too much.
pub const MEASURED_AFTER_STEPS: u64 = 10;

/// See [`MEASURED_AFTER_STEPS`].
pub const MEASURED_AFTER: Duration = Duration::from_secs(2);

/// A session's steps after this many count in the server's mean step
/// time (the prior of new sessions): its first ones are cold.
pub const WARM_AFTER_STEPS: u64 = 3;

/// Step time per horizon interval assumed before any step was measured
/// (the start-up calibration, `super::calibrate`, failed on every worker),
/// ms: N = 50 at 10 Hz is then 31 % of a worker with the margin. The
/// bench's warm steps take 2-8 ms on an idle machine, but under load
/// (40 robots arriving at once on the shared 2-core development machine)
/// the measured mean was 0.39-0.40 ms per interval, and a lower prior
/// admitted 5 robots per worker that then kept both workers 97-98 % busy
/// with 96-98 % of their replies late (docs/decisions/process-workers.md).
pub const DEFAULT_INTERVAL_COST_MS: f64 = 0.5;

/// A new session's prior is this many times the measured mean warm step
/// time: its first steps are cold, and a goal change costs a cold solve.
pub const PRIOR_MARGIN: f64 = 1.25;

/// The default of `--target-utilisation`.
pub const DEFAULT_TARGET_UTILISATION: f64 = 0.8;

/// Busy intervals of the last [`WINDOW`] (one worker's, or one session's
/// share of a worker).
#[derive(Debug, Default, Clone)]
pub struct BusyWindow {
    /// (start, end), in order of their ends; none ends before the window.
    spans: VecDeque<(Instant, Instant)>,
}

impl BusyWindow {
    /// Busy from `start` to `end`.
    pub fn record(&mut self, start: Instant, end: Instant) {
        self.spans.push_back((start, end.max(start)));
        self.prune(end);
    }

    fn prune(&mut self, now: Instant) {
        let Some(from) = now.checked_sub(WINDOW) else {
            return;
        };
        while self.spans.front().is_some_and(|&(_, e)| e < from) {
            self.spans.pop_front();
        }
    }

    /// The busy share of the window ending at `now`, in [0, 1], counting
    /// a span still running since `running` (if any).
    pub fn share(&self, now: Instant, running: Option<Instant>) -> f64 {
        self.share_since(now, running, None)
    }

    /// [`BusyWindow::share`], of the part of the window after `since`
    /// when that is later than the window's start.
    pub fn share_since(
        &self,
        now: Instant,
        running: Option<Instant>,
        since: Option<Instant>,
    ) -> f64 {
        let start = now.checked_sub(WINDOW).unwrap_or(now);
        let from = since.map_or(start, |s| s.clamp(start, now));
        let length = now.saturating_duration_since(from);
        if length.is_zero() {
            return 0.0;
        }
        let overlap = |s: Instant, e: Instant| {
            let (s, e) = (s.max(from), e.min(now));
            e.saturating_duration_since(s)
        };
        let mut busy: Duration = self.spans.iter().map(|&(s, e)| overlap(s, e)).sum();
        if let Some(s) = running {
            busy += overlap(s, now);
        }
        (busy.as_secs_f64() / length.as_secs_f64()).clamp(0.0, 1.0)
    }
}

/// What a session costs its worker.
#[derive(Debug, Clone)]
pub struct SessionLoad {
    opened: Instant,
    /// Horizon intervals of its OCP.
    pub horizon: u32,
    /// Its sampling time, s (the step period assumed until measured).
    dt_s: f64,
    /// Its linear solver: what its steps cost per interval until measured.
    pub solver: LinearSolver,
    steps: u64,
    busy: BusyWindow,
}

impl SessionLoad {
    pub fn new(opened: Instant, horizon: u32, dt_s: f64, solver: LinearSolver) -> Self {
        Self {
            opened,
            horizon,
            dt_s,
            solver,
            steps: 0,
            busy: BusyWindow::default(),
        }
    }

    /// Its demand until measured ([`prior_demand`], at its solver's cost).
    pub fn prior(&self, costs: IntervalCosts) -> f64 {
        prior_demand(self.horizon, self.dt_s, costs.get(self.solver))
    }

    /// The worker worked for this session from `start` to `end`; `step`:
    /// it was a control step (not its `Open`).
    pub fn worked(&mut self, start: Instant, end: Instant, step: bool) {
        self.steps += u64::from(step);
        self.busy.record(start, end);
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Whether the demand is measured rather than the prior.
    pub fn measured(&self, now: Instant) -> bool {
        self.steps >= MEASURED_AFTER_STEPS
            && now.saturating_duration_since(self.opened) >= MEASURED_AFTER
    }

    /// Its share of a worker's time: measured over the last [`WINDOW`]
    /// (or since it opened, if later: its step rate times its mean step
    /// time), else its prior by the server's mean step time per interval
    /// now, `interval_cost_ms`. `running`: when its request running now
    /// started.
    pub fn demand(&self, now: Instant, running: Option<Instant>, costs: IntervalCosts) -> f64 {
        if self.measured(now) {
            self.busy.share_since(now, running, Some(self.opened))
        } else {
            self.prior(costs)
        }
    }
}

/// The server's mean warm step time per horizon interval, ms, for each
/// linear solver (`mpc.linear_solver`): the start-up calibration's, moved on
/// by the sessions' warm steps. A step with `"structured"` costs about half
/// one with MUMPS (docs/decisions/kkt-solver.md), so one price for both
/// would admit half the robots a structured fleet fits, or overbook a
/// MUMPS one.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct IntervalCosts {
    mumps: Option<f64>,
    structured: Option<f64>,
}

/// Weight of the newest step in [`IntervalCosts::observe`].
pub const INTERVAL_COST_WEIGHT: f64 = 0.02;

impl IntervalCosts {
    /// The cost for `solver`; for `"structured"` before it was measured,
    /// MUMPS's (the dearer one: a safe bound).
    pub fn get(&self, solver: LinearSolver) -> Option<f64> {
        match solver {
            LinearSolver::Mumps => self.mumps,
            LinearSolver::Structured => self.structured.or(self.mumps),
        }
    }

    fn slot(&mut self, solver: LinearSolver) -> &mut Option<f64> {
        match solver {
            LinearSolver::Mumps => &mut self.mumps,
            LinearSolver::Structured => &mut self.structured,
        }
    }

    /// Sets the cost for `solver` (what the calibration measured).
    pub fn set(&mut self, solver: LinearSolver, ms: f64) {
        *self.slot(solver) = Some(ms);
    }

    /// A warm step of a `solver` session took `ms` per interval: an
    /// exponentially weighted mean ([`INTERVAL_COST_WEIGHT`]).
    pub fn observe(&mut self, solver: LinearSolver, ms: f64) {
        let c = self.slot(solver);
        *c = Some(c.map_or(ms, |old| old + INTERVAL_COST_WEIGHT * (ms - old)));
    }
}

/// The demand a new session is assumed to have until measured: it steps
/// once per `dt_s` (a controller runs at its sampling time), each step
/// costing `horizon` × `interval_cost_ms` (the server's measured mean step
/// time per interval, when there is one) with a margin for its cold
/// starts.
pub fn prior_demand(horizon: u32, dt_s: f64, interval_cost_ms: Option<f64>) -> f64 {
    let per_interval = interval_cost_ms.unwrap_or(DEFAULT_INTERVAL_COST_MS);
    let step_s = PRIOR_MARGIN * f64::from(horizon) * per_interval / 1e3;
    step_s / dt_s.max(1e-3)
}

/// One worker as admission sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkerLoad {
    pub index: usize,
    /// Sessions pinned there.
    pub sessions: usize,
    /// Their demand, summed.
    pub demand: f64,
    /// Whether its process runs.
    pub alive: bool,
    /// Whether a Plan may hold it longer than half the new session's
    /// budget (its first step would wait for it: a solve cannot be
    /// interrupted).
    pub held: bool,
}

/// Why a session is refused: the numbers for its message.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub demands: Vec<f64>,
    pub sessions: usize,
    pub needed: f64,
    pub target: f64,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let pct = |v: f64| format!("{:.0} %", 100.0 * v);
        let loads: Vec<String> = self.demands.iter().map(|&d| pct(d)).collect();
        let free = self
            .demands
            .iter()
            .map(|d| (self.target - d).max(0.0))
            .fold(0.0, f64::max);
        write!(
            f,
            "the server is at capacity: its {} session(s) take {} of the solver workers' time \
             (worker{} {}; capacity {} of each, --target-utilisation); this session would need \
             about {} of a worker and at most {} is free on one; try later, or another server",
            self.sessions,
            pct(self.demands.iter().sum::<f64>() / self.demands.len().max(1) as f64),
            if self.demands.len() == 1 { "" } else { "s" },
            loads.join(", "),
            pct(self.target),
            pct(self.needed),
            pct(free),
        )
    }
}

/// The worker a new session with demand `needed` goes to: of the live
/// workers where it fits within `target` (or that have no sessions), one
/// not held by a Plan, then the least demand, then the fewest sessions.
/// `None` when no worker is alive.
pub fn admit(workers: &[WorkerLoad], needed: f64, target: f64) -> Option<Result<usize, Refusal>> {
    let fits = |w: &WorkerLoad| w.sessions == 0 || w.demand + needed <= target;
    let best = workers.iter().filter(|w| w.alive).min_by(|a, b| {
        (!fits(a), a.held)
            .cmp(&(!fits(b), b.held))
            .then(a.demand.total_cmp(&b.demand))
            .then(a.sessions.cmp(&b.sessions))
            .then(a.index.cmp(&b.index))
    })?;
    if fits(best) {
        return Some(Ok(best.index));
    }
    Some(Err(Refusal {
        demands: workers.iter().map(|w| w.demand).collect(),
        sessions: workers.iter().map(|w| w.sessions).sum(),
        needed,
        target,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn utilisation_is_the_busy_share_of_the_last_window() {
        let t0 = Instant::now();
        let mut w = BusyWindow::default();
        assert_eq!(w.share(t0 + WINDOW, None), 0.0);
        // 10 ms of every 100 ms for 10 s: 10 %.
        for k in 0..100 {
            let s = t0 + ms(100 * k);
            w.record(s, s + ms(10));
        }
        let end = t0 + Duration::from_secs(10);
        assert!(
            (w.share(end, None) - 0.1).abs() < 1e-9,
            "{}",
            w.share(end, None)
        );
        // Older spans are forgotten: only the last window's stay.
        assert!(w.spans.len() <= 51, "{}", w.spans.len());
        // A span running for the last second counts.
        let share = w.share(end + Duration::from_secs(1), Some(end));
        assert!((share - (0.08 + 0.2)).abs() < 1e-9, "{share}");
        // Idle for a whole window: nothing.
        assert_eq!(w.share(end + WINDOW + ms(10), None), 0.0);
        // A span cut by the window's start counts for its part inside.
        let mut w = BusyWindow::default();
        w.record(t0, t0 + Duration::from_secs(2));
        let share = w.share(t0 + Duration::from_secs(6), None);
        assert!((share - 0.2).abs() < 1e-9, "{share}");
    }

    #[test]
    fn a_session_is_its_prior_until_measured_then_rate_times_step_time() {
        let t0 = Instant::now();
        let mut s = SessionLoad::new(t0, 50, 0.1, LinearSolver::Mumps);
        let prior = prior_demand(50, 0.1, Some(0.1));
        let cost = mumps_at(0.1);
        s.worked(t0, t0 + ms(3), false); // its Open
                                         // 10 Hz, 8 ms a step, for 6 s.
        let mut now = t0;
        for k in 0..60 {
            let start = t0 + ms(100 * k + 50);
            s.worked(start, start + ms(8), true);
            now = start + ms(8);
            if k == 15 {
                // Enough steps, not long enough: the prior.
                assert!(!s.measured(now));
                assert_eq!(s.demand(now, None, cost), prior);
            }
            if k == 25 {
                // Measured since it opened (2.6 s: 26 steps and its Open).
                assert!(s.measured(now));
                let d = s.demand(now, None, cost);
                let expected = (26.0 * 8.0 + 3.0) / 2558.0;
                assert!((d - expected).abs() < 1e-9, "{d} vs {expected}");
            }
        }
        assert!(s.measured(now));
        let d = s.demand(now, None, cost);
        assert!((d - 0.08).abs() < 0.002, "{d}");
        // An idle session that has never stepped keeps its prior, by the
        // server's mean step time of the moment.
        let idle = SessionLoad::new(t0, 50, 0.1, LinearSolver::Mumps);
        let later = t0 + Duration::from_secs(60);
        assert_eq!(idle.demand(later, None, cost), prior);
        assert_eq!(
            idle.demand(later, None, IntervalCosts::default()),
            prior_demand(50, 0.1, None)
        );
    }

    fn mumps_at(ms: f64) -> IntervalCosts {
        let mut c = IntervalCosts::default();
        c.set(LinearSolver::Mumps, ms);
        c
    }

    #[test]
    fn a_session_is_priced_by_its_own_solver_s_cost() {
        let t0 = Instant::now();
        let mumps = SessionLoad::new(t0, 50, 0.1, LinearSolver::Mumps);
        let structured = SessionLoad::new(t0, 50, 0.1, LinearSolver::Structured);
        // Before the structured solver was measured it costs what MUMPS does.
        let mut costs = mumps_at(0.08);
        assert_eq!(structured.prior(costs), mumps.prior(costs));
        costs.set(LinearSolver::Structured, 0.04);
        assert!((structured.prior(costs) - mumps.prior(costs) / 2.0).abs() < 1e-12);
        // Each solver's steps move its own mean only.
        costs.observe(LinearSolver::Structured, 0.14);
        assert_eq!(costs.get(LinearSolver::Mumps), Some(0.08));
        let moved = 0.04 + INTERVAL_COST_WEIGHT * 0.1;
        assert!((costs.get(LinearSolver::Structured).unwrap() - moved).abs() < 1e-12);
        // The first step of a solver never seen sets its mean.
        let mut fresh = IntervalCosts::default();
        fresh.observe(LinearSolver::Mumps, 0.3);
        assert_eq!(fresh.get(LinearSolver::Mumps), Some(0.3));
        assert_eq!(fresh.get(LinearSolver::Structured), Some(0.3));
    }

    #[test]
    fn the_prior_scales_with_horizon_and_rate() {
        let p = prior_demand(50, 0.1, None);
        assert!((p - PRIOR_MARGIN * 50.0 * DEFAULT_INTERVAL_COST_MS / 100.0).abs() < 1e-12);
        assert!((prior_demand(25, 0.1, None) - p / 2.0).abs() < 1e-12);
        assert!((prior_demand(50, 0.05, None) - 2.0 * p).abs() < 1e-12);
        // A measured cost replaces the default.
        let measured = prior_demand(50, 0.1, Some(0.1));
        assert!((measured - PRIOR_MARGIN * 0.05).abs() < 1e-12, "{measured}");
    }

    fn worker(index: usize, sessions: usize, demand: f64) -> WorkerLoad {
        WorkerLoad {
            index,
            sessions,
            demand,
            alive: true,
            held: false,
        }
    }

    #[test]
    fn admission_on_synthetic_demand() {
        // Two workers at 0.5 and 0.7 of their time, capacity 0.8 each.
        let w = [worker(0, 5, 0.5), worker(1, 7, 0.7)];
        // Fits on the less loaded one.
        assert_eq!(admit(&w, 0.2, 0.8), Some(Ok(0)));
        assert_eq!(admit(&w, 0.3, 0.8), Some(Ok(0)));
        // Would push it past its capacity: refused, although the two
        // together have 0.4 free (a session is pinned to one worker).
        let refusal = admit(&w, 0.31, 0.8).unwrap().unwrap_err();
        assert_eq!(refusal.sessions, 12);
        assert_eq!(refusal.demands, vec![0.5, 0.7]);
        let message = refusal.to_string();
        for part in [
            "at capacity",
            "12 session(s)",
            "60 %",
            "workers 50 %, 70 %",
            "capacity 80 % of each",
            "need about 31 %",
            "at most 30 % is free",
        ] {
            assert!(message.contains(part), "{part:?} not in {message:?}");
        }
        // A worker held by a long Plan is avoided while another has room,
        // and taken when only it has.
        let mut held = w;
        held[0].held = true;
        assert_eq!(admit(&held, 0.1, 0.8), Some(Ok(1)));
        assert_eq!(admit(&held, 0.2, 0.8), Some(Ok(0)));
        // A dead worker is never chosen; none alive: not a capacity question.
        held[0].alive = false;
        assert!(admit(&held, 0.2, 0.8).unwrap().is_err());
        held[1].alive = false;
        assert_eq!(admit(&held, 0.1, 0.8), None);
        // A worker without sessions takes one whatever it needs.
        let w = [worker(0, 3, 0.75), worker(1, 0, 0.0)];
        assert_eq!(admit(&w, 2.0, 0.8), Some(Ok(1)));
        // On equal demand the fewer sessions win (a measured idle session
        // counts nothing), then the lower index.
        let w = [worker(0, 4, 0.2), worker(1, 2, 0.2), worker(2, 2, 0.2)];
        assert_eq!(admit(&w, 0.1, 0.8), Some(Ok(1)));
    }
}
