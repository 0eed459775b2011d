//! A closed-loop push through the service: a [`Plant`]
//! produces observations, the server's MPC answers with velocity
//! commands over a [`Session`], the plant applies them.
//!
//! The loop is lock-step (observation → reply → plant step), so it runs
//! as fast as the server answers; with [`LoopOptions::realtime`] it is
//! paced at the control rate instead (one step per `dt` of wall time).
//!
//! A path session ([`run_path`]) ends when the true box reaches the path's
//! end (within the tolerance, having made its way along it), and records
//! the true box's lateral error to the path at every step.

use std::time::{Duration, Instant};

use freepush_config::convert::observation_msg;
use freepush_config::{BoxPath, PathTracker};
use freepush_model::Observation;
use freepush_plant::Plant;
use freepush_proto::latency::Latencies;
use freepush_proto::names::short_name_of;
use freepush_proto::v1 as pb;

use crate::session::Session;
use crate::Result;

/// Stop conditions and pacing of a closed-loop run.
#[derive(Debug, Clone, Copy)]
pub struct LoopOptions {
    /// Simulated time limit, s. Default 40.
    pub time_limit: f64,
    /// Object distance to the goal that ends the run as reached, m. Default 0.05.
    pub tolerance: f64,
    /// Pace at the control rate in wall time. Default off.
    pub realtime: bool,
    /// Limit on waiting for one reply. Default 30 s.
    pub reply_timeout: Duration,
}

impl Default for LoopOptions {
    fn default() -> Self {
        Self {
            time_limit: 40.0,
            tolerance: freepush_config::SessionSettings::default().goal_tolerance,
            realtime: false,
            reply_timeout: Duration::from_secs(30),
        }
    }
}

/// One control period of a run: the plant's truth, and the reply to what
/// the robot observed of it.
#[derive(Debug, Clone)]
pub struct StepRecord {
    /// Simulated time of the observation, s.
    pub time: f64,
    /// The true poses and velocities (the observation sent may be noisy).
    pub truth: Observation,
    /// Object distance to the goal at the observation, m (client-side).
    pub goal_distance: f64,
    pub reply: pb::ControlReply,
    /// Wall time from sending the observation to receiving its reply, ms.
    pub round_trip_ms: f64,
    /// Path runs: the true box's distance to the path at the observation, m.
    pub lateral_error: Option<f64>,
}

impl StepRecord {
    pub fn solve_ms(&self) -> f64 {
        self.reply.solve_time_us as f64 / 1e3
    }

    pub fn server_ms(&self) -> f64 {
        self.reply.server_time_us as f64 / 1e3
    }

    /// The reply's status as a short name (`converged`).
    pub fn status(&self) -> String {
        short_name_of::<pb::SolveStatus>(self.reply.status)
    }
}

/// The result of a closed-loop run.
#[derive(Debug, Clone)]
pub struct LoopOutcome {
    pub reached: bool,
    pub final_error: f64,
    pub sim_time: f64,
    pub final_truth: Observation,
    pub goal: pb::Goal,
    /// Path runs: the path's waypoints.
    pub path: Option<Vec<[f64; 2]>>,
    pub steps: Vec<StepRecord>,
    /// Stream re-opens during the run (each one makes a cold solve).
    pub reconnects: u32,
    /// Wall time of the whole run, s.
    pub wall_time: f64,
    /// The server gave the goal up after a miss (the reply's `miss`); the
    /// run ended there.
    pub given_up: Option<pb::MissReason>,
}

impl LoopOutcome {
    fn latencies(&self, ms: impl Fn(&StepRecord) -> f64) -> pb::LatencySummary {
        let mut l = Latencies::new();
        for s in &self.steps {
            l.record_ms(ms(s));
        }
        l.summary()
    }

    pub fn round_trip(&self) -> pb::LatencySummary {
        self.latencies(|s| s.round_trip_ms)
    }

    pub fn server(&self) -> pb::LatencySummary {
        self.latencies(StepRecord::server_ms)
    }

    pub fn solve(&self) -> pb::LatencySummary {
        self.latencies(StepRecord::solve_ms)
    }

    pub fn deadline_misses(&self) -> usize {
        self.steps
            .iter()
            .filter(|s| s.reply.deadline_missed)
            .count()
    }

    /// Path runs: RMSE and maximum of the true box's lateral error, m.
    pub fn lateral_error(&self) -> Option<(f64, f64)> {
        freepush_config::path::lateral_error_summary(
            self.steps.iter().filter_map(|s| s.lateral_error),
        )
    }

    /// Observations the server skipped (the last reply's session count).
    pub fn dropped(&self) -> u64 {
        self.steps
            .last()
            .map_or(0, |s| s.reply.dropped_observations)
    }
}

/// Pushes until the object is within `options.tolerance` of `goal` or the
/// simulated time limit passes. `progress` sees every step after its
/// reply. The session's goal should be `goal` (the server decides its
/// commands from its own copy).
pub async fn run(
    session: &mut Session,
    plant: &mut dyn Plant,
    goal: pb::Goal,
    options: LoopOptions,
    progress: impl FnMut(&StepRecord),
) -> Result<LoopOutcome> {
    run_target(session, plant, goal, None, options, progress).await
}

/// Pushes along `path` until the true box is at its end (within
/// `options.tolerance`) or the time limit passes. The session's path
/// should be `path`.
pub async fn run_path(
    session: &mut Session,
    plant: &mut dyn Plant,
    path: &BoxPath,
    options: LoopOptions,
    progress: impl FnMut(&StepRecord),
) -> Result<LoopOutcome> {
    let end = path.end_goal();
    let goal = pb::Goal {
        x: end[0],
        y: end[1],
        theta: end[2],
    };
    run_target(session, plant, goal, Some(path), options, progress).await
}

async fn run_target(
    session: &mut Session,
    plant: &mut dyn Plant,
    goal: pb::Goal,
    path: Option<&BoxPath>,
    options: LoopOptions,
    mut progress: impl FnMut(&StepRecord),
) -> Result<LoopOutcome> {
    session.set_reply_timeout(Some(options.reply_timeout));
    let start = Instant::now();
    let reconnects_before = session.reconnects();
    let mut ticker = options.realtime.then(|| {
        let mut t = tokio::time::interval(Duration::from_secs_f64(plant.dt()));
        t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        t
    });
    let mut steps = Vec::new();
    let distance = |p: [f64; 3]| (p[0] - goal.x).hypot(p[1] - goal.y);
    let mut tracker = PathTracker::new();
    let mut done = |p: [f64; 3]| match path {
        None => distance(p) <= options.tolerance,
        Some(path) => tracker
            .observe(path, [p[0], p[1]])
            .at_end(options.tolerance),
    };
    let mut error = distance(plant.object_pose());
    let mut reached = done(plant.object_pose());
    let mut seq = 0u64;
    let mut given_up = None;
    while !reached && given_up.is_none() && plant.time() < options.time_limit - 1e-9 {
        if let Some(t) = &mut ticker {
            t.tick().await;
        }
        let observation = observation_msg(seq, &plant.observe());
        let sent = Instant::now();
        let reply = session.step(observation).await?;
        let round_trip_ms = sent.elapsed().as_secs_f64() * 1e3;
        let truth = plant.truth();
        let record = StepRecord {
            time: plant.time(),
            truth,
            goal_distance: error,
            reply,
            round_trip_ms,
            lateral_error: path.map(|p| p.nearest([truth.object[0], truth.object[1]]).distance),
        };
        plant.step(record.reply.v, record.reply.omega);
        error = distance(plant.object_pose());
        reached = done(plant.object_pose());
        given_up = pb::MissReason::try_from(record.reply.miss)
            .ok()
            .filter(|m| *m != pb::MissReason::None);
        progress(&record);
        steps.push(record);
        seq += 1;
    }
    Ok(LoopOutcome {
        reached,
        path: path.map(|p| p.points().to_vec()),
        final_error: error,
        sim_time: plant.time(),
        final_truth: plant.truth(),
        goal,
        steps,
        reconnects: session.reconnects() - reconnects_before,
        wall_time: start.elapsed().as_secs_f64(),
        given_up,
    })
}
