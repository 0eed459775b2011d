//! A closed-loop push through the service: the embedded [`Plant`]
//! produces observations, the server's MPC answers with velocity
//! commands over a [`Session`], the plant applies them.
//!
//! The loop is lock-step (observation → reply → plant step), so it runs
//! as fast as the server answers; with [`LoopOptions::realtime`] it is
//! paced at the control rate instead (one step per `dt` of wall time).

use std::time::{Duration, Instant};

use freepush_model::State;
use freepush_proto::v1 as pb;

use crate::latency::Summary;
use crate::plant::Plant;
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
            tolerance: crate::config::DEFAULT_GOAL_TOLERANCE,
            realtime: false,
            reply_timeout: Duration::from_secs(30),
        }
    }
}

/// One control period of a run: the state observed and the reply to it.
#[derive(Debug, Clone)]
pub struct StepRecord {
    /// Simulated time of the observation, s.
    pub time: f64,
    pub state: State,
    pub object: [f64; 3],
    /// Object distance to the goal at the observation, m (client-side).
    pub goal_distance: f64,
    pub reply: pb::ControlReply,
    /// Wall time from sending the observation to receiving its reply, ms.
    pub round_trip_ms: f64,
}

impl StepRecord {
    pub fn solve_ms(&self) -> f64 {
        self.reply.solve_time_us as f64 / 1e3
    }

    pub fn server_ms(&self) -> f64 {
        self.reply.server_time_us as f64 / 1e3
    }

    /// The reply's status as a short name (`converged`).
    pub fn status(&self) -> &'static str {
        crate::json::status_name(self.reply.status)
    }
}

/// The result of a closed-loop run.
#[derive(Debug, Clone)]
pub struct LoopOutcome {
    pub reached: bool,
    pub final_error: f64,
    pub sim_time: f64,
    pub final_state: State,
    pub goal: pb::Goal,
    pub steps: Vec<StepRecord>,
    /// Stream re-opens during the run (each one makes a cold solve).
    pub reconnects: u32,
    /// Wall time of the whole run, s.
    pub wall_time: f64,
}

impl LoopOutcome {
    pub fn round_trip(&self) -> Summary {
        Summary::of(
            &self
                .steps
                .iter()
                .map(|s| s.round_trip_ms)
                .collect::<Vec<_>>(),
        )
    }

    pub fn server(&self) -> Summary {
        Summary::of(
            &self
                .steps
                .iter()
                .map(StepRecord::server_ms)
                .collect::<Vec<_>>(),
        )
    }

    pub fn solve(&self) -> Summary {
        Summary::of(
            &self
                .steps
                .iter()
                .map(StepRecord::solve_ms)
                .collect::<Vec<_>>(),
        )
    }

    pub fn deadline_misses(&self) -> usize {
        self.steps
            .iter()
            .filter(|s| s.reply.deadline_missed)
            .count()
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
    plant: &mut Plant,
    goal: pb::Goal,
    options: LoopOptions,
    mut progress: impl FnMut(&StepRecord),
) -> Result<LoopOutcome> {
    session.set_reply_timeout(Some(options.reply_timeout));
    let start = Instant::now();
    let reconnects_before = session.reconnects();
    let mut ticker = options.realtime.then(|| {
        let mut t = tokio::time::interval(Duration::from_secs_f64(plant.dt));
        t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        t
    });
    let mut steps = Vec::new();
    let mut error = plant.distance_to(&goal);
    let mut seq = 0u64;
    while error > options.tolerance && plant.time < options.time_limit - 1e-9 {
        if let Some(t) = &mut ticker {
            t.tick().await;
        }
        let observation = plant.observation(seq);
        let sent = Instant::now();
        let reply = session.step(observation).await?;
        let round_trip_ms = sent.elapsed().as_secs_f64() * 1e3;
        let record = StepRecord {
            time: plant.time,
            state: plant.state,
            object: plant.object_pose(),
            goal_distance: error,
            reply,
            round_trip_ms,
        };
        plant.step(record.reply.v, record.reply.omega);
        error = plant.distance_to(&goal);
        progress(&record);
        steps.push(record);
        seq += 1;
    }
    Ok(LoopOutcome {
        reached: error <= options.tolerance,
        final_error: error,
        sim_time: plant.time,
        final_state: plant.state,
        goal,
        steps,
        reconnects: session.reconnects() - reconnects_before,
        wall_time: start.elapsed().as_secs_f64(),
    })
}
