//! A load generator (`freepush load`): M simulated robots, each with its
//! own control stream and embedded plant, sending observations in real
//! time at a fixed rate (tokio interval, missed ticks skipped) and
//! applying the latest command they have received, as a robot would. When
//! a robot's box reaches its goal it gets a new one, so the solver stays
//! busy for the whole run. The run is bounded by its duration.
//!
//! A robot whose session the server refuses with `RESOURCE_EXHAUSTED`
//! (admission control, or `--max-sessions`) before any reply is counted as
//! refused, not as an error: the report says how many were admitted, and
//! the misses are those of the admitted ones. Given several servers, a
//! robot refused by one (or that cannot reach it) is placed on the next
//! ([`session::place`]); it is refused only when every server refused it.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use freepush_proto::v1 as pb;
use serde::Serialize;
use tokio::time::MissedTickBehavior;

use freepush_config::convert::observation_msg;
use freepush_plant::{goal_from_pose, Plant, PlantKind, PlantSettings};
use freepush_proto::latency::Latencies;

use crate::config::{self, SessionConfigBuilder};
use crate::{session, Client};

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub sessions: usize,
    /// Observations per second per robot.
    pub rate_hz: f64,
    pub duration: Duration,
    /// Distance of each goal from the box, m (bearings vary per robot).
    pub goal_distance: f64,
    /// Robot i opens its session `i / sessions · ramp_up` after the start
    /// (zero: all at once).
    pub ramp_up: Duration,
    pub config: pb::Config,
    /// The world each robot pushes in (nominal sensing).
    pub plant: PlantKind,
}

/// The summary of a load run.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// Robots requested.
    pub sessions: usize,
    /// Robots whose session the server took (not refused).
    pub admitted: usize,
    /// Robots refused with RESOURCE_EXHAUSTED before their first reply.
    pub refused: u64,
    /// The distinct refusal messages (at most [`MAX_MESSAGES`]).
    pub refusal_messages: Vec<String>,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub observations: u64,
    pub replies: u64,
    /// Observation sent → its reply received.
    pub round_trip_ms: pb::LatencySummary,
    /// Server time (receipt to reply).
    pub server_ms: pb::LatencySummary,
    /// Solver time.
    pub solve_ms: pb::LatencySummary,
    pub deadline_misses: u64,
    /// Deadline misses over replies, in [0, 1].
    pub miss_share: f64,
    /// Observations the server skipped because a newer one arrived.
    pub dropped_observations: u64,
    /// Observations that got no reply of their own (dropped or in flight at the end).
    pub unanswered: u64,
    /// Sessions that ended with an error (refusals not counted).
    pub errors: u64,
    pub error_messages: Vec<String>,
    /// Goals reached (each robot gets a new goal after reaching one).
    pub goals_reached: u64,
    /// Share of the replies whose command came from a plan made in time
    /// (not a fallback, not a deadline miss), in [0, 1].
    pub on_time_share: f64,
    /// From a goal change to the first on-time plan for it.
    pub goal_change_to_plan_ms: pb::LatencySummary,
    /// Per robot: its replies and its deadline misses, in session order.
    pub robots: Vec<RobotLine>,
    /// Sessions each server took, in the order the servers were given.
    pub admitted_per_server: Vec<u64>,
}

/// One robot's line of the report.
#[derive(Debug, Clone, Serialize)]
pub struct RobotLine {
    pub robot: usize,
    pub replies: u64,
    pub deadline_misses: u64,
    pub on_time_share: f64,
    pub goals_reached: u64,
    pub refused: bool,
    /// The index of the server that took its session.
    pub server: Option<usize>,
    pub error: Option<String>,
}

/// Distinct messages kept in a report.
pub const MAX_MESSAGES: usize = 5;

#[derive(Default)]
struct RobotResult {
    observations: u64,
    replies: u64,
    round_trip: Latencies,
    server: Latencies,
    solve: Latencies,
    deadline_misses: u64,
    dropped: u64,
    error: Option<String>,
    /// The server refused the session with RESOURCE_EXHAUSTED (its message).
    refused: Option<String>,
    /// The index of the server that took the session.
    placed_on: Option<usize>,
    goals_reached: u64,
    /// Replies with a fresh plan made in time.
    on_time: u64,
    goal_change_to_plan: Latencies,
}

impl RobotResult {
    /// Books a failure: a refusal when it is RESOURCE_EXHAUSTED before
    /// any reply, else an error.
    fn fail(&mut self, e: crate::Error) {
        if self.replies == 0 && e.code() == Some(tonic::Code::ResourceExhausted) {
            self.refused = Some(e.message().unwrap_or_default().to_string());
        } else {
            self.error = Some(e.to_string());
        }
    }

    /// Books one reply; `goal_changed` is when the goal last moved with no
    /// on-time plan since.
    fn reply(&mut self, r: &pb::ControlReply, goal_changed: &mut Option<Instant>) {
        self.replies += 1;
        self.server.record(Duration::from_micros(r.server_time_us));
        self.solve.record(Duration::from_micros(r.solve_time_us));
        self.deadline_misses += u64::from(r.deadline_missed);
        self.dropped = self.dropped.max(r.dropped_observations);
        let on_time = !r.deadline_missed && r.source == pb::CommandSource::Plan as i32;
        if on_time {
            self.on_time += 1;
            if let Some(t) = goal_changed.take() {
                self.goal_change_to_plan.record(t.elapsed());
            }
        }
    }
}

fn share(part: u64, whole: u64) -> f64 {
    if whole == 0 {
        0.0
    } else {
        part as f64 / whole as f64
    }
}

/// Bearing of robot `i`'s `k`-th goal, degrees: spread over ±40°.
fn bearing(i: usize, k: u64) -> f64 {
    let golden = 0.618_033_988_75;
    let u = ((i as f64 + 1.0) * golden + k as f64 * 0.381_966).fract();
    -40.0 + 80.0 * u
}

async fn robot(clients: &[Client], i: usize, options: LoadOptions, end: Instant) -> RobotResult {
    let mut out = RobotResult::default();
    tokio::time::sleep(
        options
            .ramp_up
            .mul_f64(i as f64 / options.sessions.max(1) as f64),
    )
    .await;
    let period = Duration::from_secs_f64(1.0 / options.rate_hz);
    let c = match config::effective(&options.config) {
        Ok(c) => c,
        Err(e) => {
            out.error = Some(format!("config.{e}"));
            return out;
        }
    };
    let start = [0.0; freepush_model::NX];
    let mut plant = match PlantSettings::nominal(options.plant).build(
        &c.robot,
        &c.object,
        &start,
        period.as_secs_f64(),
    ) {
        Ok(p) => p,
        Err(e) => {
            out.error = Some(e.to_string());
            return out;
        }
    };
    let new_goal = |pose: [f64; 3], k: u64| {
        let g = goal_from_pose(pose, options.goal_distance, bearing(i, k));
        config::goal(g[0], g[1])
    };
    let mut goal = new_goal(plant.object_pose(), 0);
    let tolerance = freepush_config::SessionSettings::default().goal_tolerance;
    let session_config = SessionConfigBuilder::new(goal.x, goal.y)
        .config(options.config.clone())
        .session_name(format!("load-{i}"))
        .build();
    // The first exchange places the session: on the next server while
    // one refuses it (full) or cannot be reached.
    let first_sent = Instant::now();
    let placed = session::place(
        clients,
        i % clients.len(),
        session_config,
        observation_msg(0, &plant.observe()),
    )
    .await;
    let (session, first_reply, server) = match placed {
        Ok(p) => p,
        Err(e) => {
            out.fail(e);
            return out;
        }
    };
    out.placed_on = Some(server);
    out.observations += 1;
    out.round_trip.record(first_sent.elapsed());
    let mut goal_changed: Option<Instant> = None;
    out.reply(&first_reply, &mut goal_changed);
    let mut command = (first_reply.v, first_reply.omega);
    let (mut tx, mut rx) = session.split();
    // Independent robots do not tick in step: spread the sessions' phases
    // evenly over one period instead of sending every observation at once.
    let phase = period.mul_f64(i as f64 / options.sessions.max(1) as f64);
    let mut interval = tokio::time::interval_at(tokio::time::Instant::now() + phase, period);
    interval.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut sent_at: BTreeMap<u64, Instant> = BTreeMap::new();
    let mut seq = 1u64;
    let end = tokio::time::Instant::from_std(end);
    loop {
        tokio::select! {
            _ = tokio::time::sleep_until(end) => break,
            _ = interval.tick() => {
                plant.step(command.0, command.1);
                let p = plant.object_pose();
                if (p[0] - goal.x).hypot(p[1] - goal.y) <= tolerance {
                    out.goals_reached += 1;
                    goal = new_goal(p, out.goals_reached);
                    if let Err(e) = tx.set_goal(goal).await {
                        out.error = Some(e.to_string());
                        break;
                    }
                    goal_changed = Some(Instant::now());
                }
                sent_at.insert(seq, Instant::now());
                if let Err(e) = tx.send(observation_msg(seq, &plant.observe())).await {
                    // A stream refused before its first reply may end
                    // while this is sent: its status says why.
                    match tokio::time::timeout(Duration::from_secs(1), rx.next_reply()).await {
                        Ok(Err(status)) => out.fail(status),
                        _ => out.error = Some(e.to_string()),
                    }
                    break;
                }
                out.observations += 1;
                seq += 1;
            }
            reply = rx.next_reply() => match reply {
                Ok(Some(r)) => {
                    let now = Instant::now();
                    if let Some(t) = sent_at.remove(&r.seq) {
                        out.round_trip.record(now - t);
                    }
                    // Older observations were skipped by the server.
                    sent_at = sent_at.split_off(&r.seq);
                    out.reply(&r, &mut goal_changed);
                    command = (r.v, r.omega);
                }
                Ok(None) => {
                    out.error = Some("the server ended the stream".into());
                    break;
                }
                Err(e) => {
                    out.fail(e);
                    break;
                }
            }
        }
    }
    // Half-close and collect what is still in flight (briefly).
    tx.close();
    if out.error.is_none() && out.refused.is_none() {
        let drain = async {
            while let Ok(Some(r)) = rx.next_reply().await {
                if let Some(t) = sent_at.remove(&r.seq) {
                    out.round_trip.record(t.elapsed());
                }
                out.reply(&r, &mut goal_changed);
            }
        };
        let _ = tokio::time::timeout(Duration::from_secs(2), drain).await;
    }
    out
}

/// Runs the load over `clients` (robot i starts on server i mod n and is
/// placed on the next while one refuses it, [`session::place`]) and
/// summarises it.
pub async fn run(clients: &[Client], options: LoadOptions) -> LoadReport {
    let start = Instant::now();
    let end = start + options.duration;
    let tasks: Vec<_> = (0..options.sessions)
        .map(|i| {
            let clients = clients.to_vec();
            let options = options.clone();
            tokio::spawn(async move { robot(&clients, i, options, end).await })
        })
        .collect();
    let mut results = Vec::new();
    for t in tasks {
        results.push(t.await.unwrap_or_else(|e| RobotResult {
            error: Some(format!("task failed: {e}")),
            ..Default::default()
        }));
    }
    let all = |f: fn(&RobotResult) -> &Latencies| {
        let mut l = Latencies::new();
        for r in &results {
            l.merge(f(r));
        }
        l.summary()
    };
    let distinct = |f: fn(&RobotResult) -> Option<String>| {
        let mut m: Vec<String> = results.iter().filter_map(f).collect();
        m.sort();
        m.dedup();
        m.truncate(MAX_MESSAGES);
        m
    };
    let error_messages = distinct(|r| r.error.clone());
    let refused = results.iter().filter(|r| r.refused.is_some()).count();
    let observations: u64 = results.iter().map(|r| r.observations).sum();
    let replies: u64 = results.iter().map(|r| r.replies).sum();
    let deadline_misses = results.iter().map(|r| r.deadline_misses).sum();
    LoadReport {
        sessions: options.sessions,
        admitted: options.sessions - refused,
        refused: refused as u64,
        refusal_messages: distinct(|r| r.refused.clone()),
        rate_hz: options.rate_hz,
        duration_s: start.elapsed().as_secs_f64(),
        observations,
        replies,
        round_trip_ms: all(|r| &r.round_trip),
        server_ms: all(|r| &r.server),
        solve_ms: all(|r| &r.solve),
        deadline_misses,
        miss_share: share(deadline_misses, replies),
        dropped_observations: results.iter().map(|r| r.dropped).sum(),
        unanswered: observations.saturating_sub(replies),
        errors: results.iter().filter(|r| r.error.is_some()).count() as u64,
        error_messages,
        goals_reached: results.iter().map(|r| r.goals_reached).sum(),
        on_time_share: share(results.iter().map(|r| r.on_time).sum(), replies),
        goal_change_to_plan_ms: all(|r| &r.goal_change_to_plan),
        admitted_per_server: (0..clients.len())
            .map(|k| results.iter().filter(|r| r.placed_on == Some(k)).count() as u64)
            .collect(),
        robots: results
            .iter()
            .enumerate()
            .map(|(i, r)| RobotLine {
                robot: i,
                replies: r.replies,
                deadline_misses: r.deadline_misses,
                on_time_share: share(r.on_time, r.replies),
                goals_reached: r.goals_reached,
                refused: r.refused.is_some(),
                server: r.placed_on,
                error: r.error.clone(),
            })
            .collect(),
    }
}

/// Whether `address` points at this machine (`freepush load` refuses others).
pub fn is_loopback(address: &str) -> bool {
    let Ok(uri) = address.parse::<tonic::transport::Uri>() else {
        return false;
    };
    match uri.host() {
        Some("localhost") => true,
        Some(h) => h
            .trim_start_matches('[')
            .trim_end_matches(']')
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback()),
        None => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replies_are_booked_with_their_goal_change_latency() {
        let mut r = RobotResult::default();
        let mut changed = Some(Instant::now());
        let late = pb::ControlReply {
            deadline_missed: true,
            source: pb::CommandSource::PreviousPlan as i32,
            ..Default::default()
        };
        r.reply(&late, &mut changed);
        assert!(changed.is_some(), "a miss is no plan for the new goal");
        let fresh = pb::ControlReply {
            source: pb::CommandSource::Plan as i32,
            ..Default::default()
        };
        r.reply(&fresh, &mut changed);
        assert!(changed.is_none());
        assert_eq!((r.replies, r.deadline_misses, r.on_time), (2, 1, 1));
        assert_eq!(r.goal_change_to_plan.count(), 1);
        assert_eq!(share(r.on_time, r.replies), 0.5);
    }

    #[test]
    fn a_resource_exhausted_before_any_reply_is_a_refusal() {
        let exhausted = || crate::Error::Status {
            code: tonic::Code::ResourceExhausted,
            message: "the server is at capacity".into(),
        };
        let mut r = RobotResult::default();
        r.fail(exhausted());
        assert_eq!(r.refused.as_deref(), Some("the server is at capacity"));
        assert!(r.error.is_none());
        // After a reply it is an error of an admitted session.
        let mut r = RobotResult::default();
        r.reply(&pb::ControlReply::default(), &mut None);
        r.fail(exhausted());
        assert!(r.refused.is_none());
        assert!(r.error.is_some());
        // Another code is an error.
        let mut r = RobotResult::default();
        r.fail(crate::Error::Status {
            code: tonic::Code::Internal,
            message: "x".into(),
        });
        assert!(r.refused.is_none() && r.error.is_some());
    }

    #[test]
    fn loopback_only() {
        assert!(is_loopback("http://127.0.0.1:50051"));
        assert!(is_loopback("http://localhost:1"));
        assert!(is_loopback("http://[::1]:1"));
        assert!(!is_loopback("http://10.0.0.1:50051"));
        assert!(!is_loopback("http://example.com:50051"));
    }

    #[test]
    fn bearings_vary_and_stay_in_range() {
        let b: Vec<f64> = (0..8).map(|i| bearing(i, 0)).collect();
        assert!(b.iter().all(|x| (-40.0..=40.0).contains(x)));
        let mut s = b.clone();
        s.sort_by(f64::total_cmp);
        s.dedup();
        assert_eq!(s.len(), 8);
        assert_ne!(bearing(0, 0), bearing(0, 1));
    }
}
