//! Counters and latency histograms (HdrHistogram, microseconds) for the
//! server and each live session, with the workers' utilisation and the
//! sessions' demand ([`super::capacity`]), as `GetStats` replies and as
//! Prometheus text.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

use freepush_proto::v1 as pb;
use hdrhistogram::Histogram;

use super::pool::{lock, WorkerSnapshot};

/// Highest latency tracked, µs (one hour); longer ones saturate.
const MAX_US: u64 = 3_600_000_000;

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_US, 3).expect("static histogram bounds")
}

fn us(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

#[derive(Clone)]
struct Latency {
    hist: Histogram<u64>,
    sum_us: u128,
}

impl Latency {
    fn new() -> Self {
        Self {
            hist: histogram(),
            sum_us: 0,
        }
    }

    fn record(&mut self, d: Duration) {
        let v = us(d);
        self.hist.saturating_record(v);
        self.sum_us += u128::from(v);
    }

    fn summary(&self) -> pb::LatencySummary {
        let h = &self.hist;
        if h.is_empty() {
            return pb::LatencySummary::default();
        }
        let ms = |v: u64| v as f64 / 1e3;
        pb::LatencySummary {
            count: h.len(),
            p50_ms: ms(h.value_at_quantile(0.50)),
            p90_ms: ms(h.value_at_quantile(0.90)),
            p99_ms: ms(h.value_at_quantile(0.99)),
            max_ms: ms(h.max()),
        }
    }
}

/// What one control step (or Plan call) did, for the books.
#[derive(Debug, Clone, Copy)]
pub struct StepRecord {
    pub failed: bool,
    pub deadline_missed: bool,
    pub solve_time: Duration,
    pub server_time: Duration,
}

#[derive(Clone)]
struct Counters {
    solves: u64,
    failures: u64,
    deadline_misses: u64,
    dropped: u64,
    solve: Latency,
    server: Latency,
}

impl Counters {
    fn new() -> Self {
        Self {
            solves: 0,
            failures: 0,
            deadline_misses: 0,
            dropped: 0,
            solve: Latency::new(),
            server: Latency::new(),
        }
    }

    fn record(&mut self, r: &StepRecord) {
        self.solves += 1;
        self.failures += u64::from(r.failed);
        self.deadline_misses += u64::from(r.deadline_missed);
        self.solve.record(r.solve_time);
        self.server.record(r.server_time);
    }
}

struct SessionEntry {
    name: String,
    caller: String,
    worker: u32,
    counters: Counters,
    misses: Misses,
}

/// A session's new routes and goals given up ([`Stats::pose_goal`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Misses {
    reroutes: u64,
    reroute_travel: f64,
    given_up: u64,
    /// The goal (its version) last reported, its new routes and their
    /// length so far, and whether it has been given up.
    goal: Option<(u64, u32, f64, bool)>,
}

impl Misses {
    fn record(&mut self, version: u64, reroutes: u32, travel: f64, given_up: bool) {
        let (before, before_travel, before_given_up) = match self.goal {
            Some((v, r, t, g)) if v == version => (r, t, g),
            _ => (0, 0.0, false),
        };
        self.reroutes += u64::from(reroutes.saturating_sub(before));
        self.reroute_travel += (travel - before_travel).max(0.0);
        self.given_up += u64::from(given_up && !before_given_up);
        self.goal = Some((version, reroutes, travel, given_up));
    }
}

struct Inner {
    server: Counters,
    sessions: BTreeMap<u64, SessionEntry>,
    total_sessions: u64,
    contact_lost: u64,
    goal_reached: u64,
    plan_calls: u64,
    simulate_calls: u64,
    worker_restarts: u64,
    rejected_sessions: u64,
    refused_at_capacity: u64,
    transport: Latency,
}

pub struct Stats {
    inner: Mutex<Inner>,
}

impl Default for Stats {
    fn default() -> Self {
        Self::new()
    }
}

/// Upper bounds of the Prometheus histogram buckets, seconds.
const BUCKETS_S: [f64; 14] = [
    0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25,
];
const TRANSPORT_BUCKETS_S: [f64; 8] = [
    0.00002, 0.00005, 0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005,
];

impl Stats {
    pub fn new() -> Self {
        Self {
            inner: Mutex::new(Inner {
                server: Counters::new(),
                sessions: BTreeMap::new(),
                total_sessions: 0,
                contact_lost: 0,
                goal_reached: 0,
                plan_calls: 0,
                simulate_calls: 0,
                worker_restarts: 0,
                rejected_sessions: 0,
                refused_at_capacity: 0,
                transport: Latency::new(),
            }),
        }
    }

    /// Session `id` named `name`, opened by `caller` (a token's name, or
    /// empty), pinned to `worker`.
    pub fn session_opened(&self, id: u64, name: &str, caller: &str, worker: usize) {
        let mut s = lock(&self.inner);
        s.total_sessions += 1;
        s.sessions.insert(
            id,
            SessionEntry {
                name: name.to_string(),
                caller: caller.to_string(),
                worker: worker as u32,
                counters: Counters::new(),
                misses: Misses::default(),
            },
        );
    }

    pub fn session_closed(&self, id: u64) {
        lock(&self.inner).sessions.remove(&id);
    }

    pub fn session_rejected(&self) {
        lock(&self.inner).rejected_sessions += 1;
    }

    /// A Control stream refused by admission control.
    pub fn session_refused_at_capacity(&self) {
        lock(&self.inner).refused_at_capacity += 1;
    }

    pub fn step(&self, session: Option<u64>, r: &StepRecord) {
        let mut s = lock(&self.inner);
        s.server.record(r);
        if let Some(e) = session.and_then(|id| s.sessions.get_mut(&id)) {
            e.counters.record(r);
        }
    }

    /// A pose-goal step of session `id` answered by its worker: its goal
    /// (`version`), the goal's new routes and their length so far, m, and
    /// whether the goal is given up. The session's counts add what is new.
    pub fn pose_goal(&self, id: u64, version: u64, reroutes: u32, travel: f64, given_up: bool) {
        if let Some(e) = lock(&self.inner).sessions.get_mut(&id) {
            e.misses.record(version, reroutes, travel, given_up);
        }
    }

    /// A worker round trip minus the worker's own handling time.
    pub fn transport(&self, d: Duration) {
        lock(&self.inner).transport.record(d);
    }

    /// Transport overhead so far (count, p50, p99, max in µs).
    pub fn transport_summary(&self) -> pb::LatencySummary {
        lock(&self.inner).transport.summary()
    }

    pub fn dropped(&self, session: u64) {
        let mut s = lock(&self.inner);
        s.server.dropped += 1;
        if let Some(e) = s.sessions.get_mut(&session) {
            e.counters.dropped += 1;
        }
    }

    pub fn contact_lost(&self) {
        lock(&self.inner).contact_lost += 1;
    }

    pub fn goal_reached(&self) {
        lock(&self.inner).goal_reached += 1;
    }

    pub fn plan_call(&self) {
        lock(&self.inner).plan_calls += 1;
    }

    pub fn simulate_call(&self) {
        lock(&self.inner).simulate_calls += 1;
    }

    pub fn worker_restarted(&self) {
        lock(&self.inner).worker_restarts += 1;
    }

    /// The `GetStats` reply, with the workers as `workers` shows them and
    /// the admission target `target_utilisation`.
    pub fn reply(&self, workers: &[WorkerSnapshot], target_utilisation: f64) -> pb::StatsReply {
        let demand = |id: u64| {
            workers
                .iter()
                .flat_map(|w| &w.sessions)
                .find(|(s, _, _)| *s == id)
                .map_or((0.0, false), |&(_, d, m)| (d, m))
        };
        let s = lock(&self.inner);
        pb::StatsReply {
            solves: s.server.solves,
            failures: s.server.failures,
            deadline_misses: s.server.deadline_misses,
            dropped_observations: s.server.dropped,
            solve: Some(s.server.solve.summary()),
            server: Some(s.server.server.summary()),
            active_sessions: s.sessions.len() as u32,
            total_sessions: s.total_sessions,
            sessions: s
                .sessions
                .iter()
                .map(|(id, e)| pb::SessionStats {
                    id: *id,
                    name: e.name.clone(),
                    solves: e.counters.solves,
                    failures: e.counters.failures,
                    deadline_misses: e.counters.deadline_misses,
                    dropped_observations: e.counters.dropped,
                    solve: Some(e.counters.solve.summary()),
                    server: Some(e.counters.server.summary()),
                    worker: e.worker,
                    demand: demand(*id).0,
                    demand_measured: demand(*id).1,
                    caller: e.caller.clone(),
                    reroutes: e.misses.reroutes,
                    reroute_travel: e.misses.reroute_travel,
                    misses: e.misses.given_up,
                })
                .collect(),
            workers: workers
                .iter()
                .map(|w| pb::WorkerStats {
                    index: w.index as u32,
                    alive: w.alive,
                    utilisation: w.utilisation,
                    demand: w.demand,
                    sessions: w.sessions.len() as u32,
                })
                .collect(),
            target_utilisation,
            refused_at_capacity: s.refused_at_capacity,
            refused_max_sessions: s.rejected_sessions,
            // The pool's; the service fills it in.
            step_ms_per_interval: 0.0,
        }
    }

    /// The Prometheus text exposition (format 0.0.4).
    pub fn prometheus(&self, workers: &[WorkerSnapshot], target_utilisation: f64) -> String {
        let workers_alive = workers.iter().filter(|w| w.alive).count();
        let s = lock(&self.inner);
        let mut out = String::new();
        let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} {kind}");
            let _ = writeln!(out, "{name} {value}");
        };
        metric(
            "freepush_solves_total",
            "counter",
            "Control steps and Plan calls that ran the solver.",
            s.server.solves as f64,
        );
        metric(
            "freepush_solve_failures_total",
            "counter",
            "Solver runs without a usable new plan (fallback to the previous plan or stop).",
            s.server.failures as f64,
        );
        metric(
            "freepush_deadline_misses_total",
            "counter",
            "Solver runs stopped by their deadline.",
            s.server.deadline_misses as f64,
        );
        metric(
            "freepush_dropped_observations_total",
            "counter",
            "Observations replaced by a newer one before they were planned for.",
            s.server.dropped as f64,
        );
        metric(
            "freepush_contact_lost_total",
            "counter",
            "Observations answered with CONTACT_LOST.",
            s.contact_lost as f64,
        );
        metric(
            "freepush_goal_reached_total",
            "counter",
            "Observations answered with goal_reached (no solve).",
            s.goal_reached as f64,
        );
        metric(
            "freepush_plan_requests_total",
            "counter",
            "Plan calls.",
            s.plan_calls as f64,
        );
        metric(
            "freepush_simulate_requests_total",
            "counter",
            "Simulate calls.",
            s.simulate_calls as f64,
        );
        metric(
            "freepush_sessions_total",
            "counter",
            "Control sessions opened.",
            s.total_sessions as f64,
        );
        metric(
            "freepush_sessions_rejected_total",
            "counter",
            "Control streams refused because max-sessions was reached.",
            s.rejected_sessions as f64,
        );
        metric(
            "freepush_sessions_refused_at_capacity_total",
            "counter",
            "Control streams refused because the workers were at capacity (admission control).",
            s.refused_at_capacity as f64,
        );
        metric(
            "freepush_target_utilisation",
            "gauge",
            "Capacity of each worker for sessions' demand (--target-utilisation).",
            target_utilisation,
        );
        metric(
            "freepush_active_sessions",
            "gauge",
            "Control sessions open now.",
            s.sessions.len() as f64,
        );
        metric(
            "freepush_worker_restarts_total",
            "counter",
            "Solver worker processes that died and were restarted.",
            s.worker_restarts as f64,
        );
        metric(
            "freepush_workers",
            "gauge",
            "Solver worker processes configured.",
            workers.len() as f64,
        );
        metric(
            "freepush_workers_alive",
            "gauge",
            "Solver worker processes running now.",
            workers_alive as f64,
        );
        let mut per_worker = |name: &str, help: &str, value: fn(&WorkerSnapshot) -> f64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} gauge");
            for w in workers {
                let _ = writeln!(out, "{name}{{worker=\"{}\"}} {}", w.index, value(w));
            }
        };
        per_worker(
            "freepush_worker_utilisation",
            "Share of the last 5 s the solver worker was busy.",
            |w| w.utilisation,
        );
        per_worker(
            "freepush_worker_demand",
            "Demand of the sessions pinned to the worker (share of its time), summed.",
            |w| w.demand,
        );
        per_worker(
            "freepush_worker_sessions",
            "Control sessions pinned to the worker.",
            |w| w.sessions.len() as f64,
        );
        histogram_text(
            &mut out,
            "freepush_solve_duration_seconds",
            "Solver wall time per control step or Plan call.",
            &s.server.solve,
            &BUCKETS_S,
        );
        histogram_text(
            &mut out,
            "freepush_server_duration_seconds",
            "Observation receipt to reply send, for steps that ran the solver.",
            &s.server.server,
            &BUCKETS_S,
        );
        histogram_text(
            &mut out,
            "freepush_worker_transport_seconds",
            "Worker round trip minus the worker's handling time (the process hop's overhead).",
            &s.transport,
            &TRANSPORT_BUCKETS_S,
        );
        out
    }
}

fn histogram_text(out: &mut String, name: &str, help: &str, l: &Latency, buckets: &[f64]) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} histogram");
    for le in buckets {
        let bound_us = (le * 1e6).round() as u64;
        let count = if l.hist.is_empty() {
            0
        } else {
            l.hist.count_between(0, bound_us)
        };
        let _ = writeln!(out, "{name}_bucket{{le=\"{le}\"}} {count}");
    }
    let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", l.hist.len());
    let _ = writeln!(out, "{name}_sum {}", l.sum_us as f64 / 1e6);
    let _ = writeln!(out, "{name}_count {}", l.hist.len());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_counts_each_new_route_and_each_goal_given_up_once() {
        let mut m = Misses::default();
        // Goal 0: repeated reports of one reroute of 4 m, then a second of 3 m.
        m.record(0, 0, 0.0, false);
        m.record(0, 1, 4.0, false);
        m.record(0, 1, 4.0, false);
        m.record(0, 2, 7.0, false);
        // Goal 1: given up on its first miss, reported on every later step.
        m.record(1, 0, 0.0, true);
        m.record(1, 0, 0.0, true);
        // Goal 2: one reroute, then given up.
        m.record(2, 1, 2.5, false);
        m.record(2, 1, 2.5, true);
        assert_eq!((m.reroutes, m.given_up), (3, 2));
        assert!((m.reroute_travel - 9.5).abs() < 1e-12, "{m:?}");
    }

    #[test]
    fn server_and_session_books() {
        let stats = Stats::new();
        stats.session_opened(1, "a", "robot-7", 0);
        stats.session_opened(2, "b", "", 1);
        for ms in 1..=100u64 {
            stats.step(
                Some(1),
                &StepRecord {
                    failed: ms == 100,
                    deadline_missed: ms > 98,
                    solve_time: Duration::from_millis(ms),
                    server_time: Duration::from_millis(ms + 1),
                },
            );
        }
        stats.dropped(2);
        let workers = [
            WorkerSnapshot {
                index: 0,
                alive: true,
                utilisation: 0.25,
                demand: 0.125,
                sessions: vec![(1, 0.125, true)],
            },
            WorkerSnapshot {
                index: 1,
                alive: false,
                utilisation: 0.0,
                demand: 0.5,
                sessions: vec![(2, 0.5, false)],
            },
        ];
        stats.session_refused_at_capacity();
        let r = stats.reply(&workers, 0.75);
        assert_eq!((r.solves, r.failures, r.deadline_misses), (100, 1, 2));
        assert_eq!(r.dropped_observations, 1);
        assert_eq!(r.active_sessions, 2);
        let solve = r.solve.unwrap();
        assert_eq!(solve.count, 100);
        assert!((solve.p50_ms - 50.0).abs() < 0.1, "{solve:?}");
        assert!((solve.p99_ms - 99.0).abs() < 0.1, "{solve:?}");
        assert!((solve.max_ms - 100.0).abs() < 0.1, "{solve:?}");
        assert_eq!(r.sessions[0].solves, 100);
        assert_eq!(r.sessions[1].dropped_observations, 1);
        assert_eq!(r.sessions[1].worker, 1);
        assert_eq!(r.sessions[0].caller, "robot-7");
        assert_eq!(r.sessions[1].caller, "");
        assert_eq!(
            (r.sessions[0].demand, r.sessions[0].demand_measured),
            (0.125, true)
        );
        assert_eq!(
            (r.sessions[1].demand, r.sessions[1].demand_measured),
            (0.5, false)
        );
        assert_eq!(r.workers.len(), 2);
        assert_eq!(
            (
                r.workers[0].utilisation,
                r.workers[0].demand,
                r.workers[0].sessions
            ),
            (0.25, 0.125, 1)
        );
        assert!(r.workers[0].alive && !r.workers[1].alive);
        assert_eq!(r.target_utilisation, 0.75);
        assert_eq!((r.refused_at_capacity, r.refused_max_sessions), (1, 0));
        stats.session_closed(1);
        let r = stats.reply(&workers, 0.75);
        assert_eq!(r.active_sessions, 1);
        assert_eq!(r.total_sessions, 2);
        assert_eq!(r.solves, 100);

        let text = stats.prometheus(&workers, 0.75);
        for line in [
            "freepush_worker_utilisation{worker=\"0\"} 0.25\n",
            "freepush_worker_demand{worker=\"1\"} 0.5\n",
            "freepush_worker_sessions{worker=\"0\"} 1\n",
            "freepush_workers 2\n",
            "freepush_workers_alive 1\n",
            "freepush_target_utilisation 0.75\n",
            "freepush_sessions_refused_at_capacity_total 1\n",
        ] {
            assert!(text.contains(line), "{line:?} not in {text}");
        }
        assert!(text.contains("freepush_solves_total 100\n"), "{text}");
        assert!(text.contains("freepush_active_sessions 1\n"), "{text}");
        assert!(
            text.contains("freepush_solve_duration_seconds_bucket{le=\"0.01\"} 10\n"),
            "{text}"
        );
        assert!(
            text.contains("freepush_solve_duration_seconds_count 100\n"),
            "{text}"
        );
    }
}
