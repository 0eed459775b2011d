//! Start-up calibration of admission control's prior: before the server
//! takes requests, each worker runs a short closed loop of the default
//! configuration on the model plant for each linear solver, and the mean
//! of its warm steps' time per horizon interval becomes the server's
//! measured step cost for that solver ([`Pool::interval_costs`]), which
//! prices the sessions not yet measured
//! ([`super::capacity::prior_demand`]). The mean, not the median: a
//! session's demand is its step rate times its *mean* step time, and the
//! measured cost that follows the calibration is a running mean too.
//!
//! Steps are priced by the CPU time the worker spent on them, not their
//! wall time: the wall time grows with whatever else the machine runs in
//! those 1.5 s, and moved the calibration 2x between five fresh starts
//! (admitting 4 to 10 of 40 robots); CPU time is the machine's speed. Once
//! sessions are measured, their demand (wall time) takes over.
//!
//! Without it, robots that arrive together on a fresh server are admitted
//! on a fixed guess ([`super::capacity::DEFAULT_INTERVAL_COST_MS`]), chosen
//! for a machine loaded by other work. On a quiet machine that guess
//! admitted 4 of 40 robots arriving at once, where 26 arriving over 20 s
//! were carried with 0.3 % of their replies late (docs/decisions/process-workers.md). The calibration measures this machine as it is when the server
//! starts.

use std::sync::Arc;
use std::time::{Duration, Instant};

use freepush_model::{ContactEstimate, Observation};
use freepush_plant::model::ModelPlant;
use freepush_plant::Plant;

use super::capacity::WARM_AFTER_STEPS;
use super::pool::Pool;
use super::protocol::{self as wire, request, response};
use crate::sim::Scenario;
use crate::Config;
use freepush_config::LinearSolver;

/// Steps of each worker's closed loop: a cold start, then warm steps.
pub const STEPS: usize = 25;

/// Session ids of the calibration, one per worker, far from the service's.
const SESSION_BASE: u64 = u64::MAX - 1024;

/// The linear solvers priced, in the order each worker measures them.
const SOLVERS: [LinearSolver; 2] = [LinearSolver::Mumps, LinearSolver::Structured];

/// Runs the calibration on every worker at once and sets the pool's step
/// cost of each linear solver from it: every worker measures each solver in
/// turn (about 0.1 s each). One solver per worker instead spread MUMPS's
/// cost over six fresh starts by 1.21x (0.071 to 0.086 ms per interval,
/// 28 to 36 of 40 robots admitted), where every worker's steps together
/// had spread it by 1.03x (docs/decisions/admission.md). Returns the
/// measured cost per interval, ms, of the default configuration's solver,
/// or `None` when no worker answered for it (the server then starts on the
/// fixed guess).
pub async fn calibrate(pool: &Arc<Pool>) -> Option<f64> {
    let started = Instant::now();
    let tasks: Vec<_> = (0..pool.len())
        .map(|index| {
            let pool = pool.clone();
            tokio::spawn(async move {
                let mut measured = Vec::new();
                for solver in SOLVERS {
                    measured.push((solver, run(&pool, index, solver).await));
                }
                measured
            })
        })
        .collect();
    let mut per_interval: Vec<(LinearSolver, Vec<f64>)> =
        SOLVERS.iter().map(|&s| (s, Vec::new())).collect();
    for (index, task) in tasks.into_iter().enumerate() {
        match task.await {
            Ok(runs) => {
                for (solver, result) in runs {
                    match result {
                        Ok(times) => {
                            if let Some((_, all)) =
                                per_interval.iter_mut().find(|(s, _)| *s == solver)
                            {
                                all.extend(times);
                            }
                        }
                        Err(e) => {
                            tracing::warn!(worker = index, ?solver, error = %e, "calibration failed")
                        }
                    }
                }
            }
            Err(e) => tracing::warn!(worker = index, error = %e, "calibration task failed"),
        }
    }
    let mut default_cost = None;
    for (solver, mut times) in per_interval {
        if times.is_empty() {
            continue;
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        pool.set_interval_cost_ms(solver, mean);
        if solver == LinearSolver::default() {
            default_cost = Some(mean);
        }
        tracing::info!(
            ?solver,
            step_ms_per_interval = mean,
            median_ms_per_interval = median,
            warm_steps = times.len(),
            took_ms = started.elapsed().as_secs_f64() * 1e3,
            "calibrated the admission prior"
        );
    }
    default_cost
}

/// One worker's closed loop of the default configuration with `solver`:
/// each warm step's time per interval, ms.
async fn run(pool: &Arc<Pool>, index: usize, solver: LinearSolver) -> Result<Vec<f64>, String> {
    let mut config = Config::default();
    config.mpc.linear_solver = solver;
    let model = config.model();
    let horizon = config.mpc.horizon as f64;
    let budget = Duration::from_secs_f64(config.mpc.deadline_ms / 1e3);
    let scenario = Scenario::relative("calibration", &model, 0.0, 1.5, 30.0);
    let mut plant = ModelPlant::new(model, scenario.start, config.mpc.dt);
    let which = SOLVERS.iter().position(|&s| s == solver).unwrap_or(0);
    let session = SESSION_BASE + (index * SOLVERS.len() + which) as u64;
    let pin = pool
        .open_on(
            index,
            session,
            &config,
            &freepush_config::SessionSettings::default(),
        )
        .await
        .map_err(|e| e.to_string())?;
    let mut previous: Option<(Observation, ContactEstimate)> = None;
    let mut times = Vec::with_capacity(STEPS);
    for k in 0..STEPS {
        let obs = plant.observe();
        let estimate = model.estimate(&obs, previous.as_ref().map(|(o, e)| (o, e)));
        let answer = pin
            .call(request::Body::Step(wire::Step {
                session,
                state: estimate.state.to_vec(),
                goal: scenario.goal.to_vec(),
                deadline_monotonic_ns: wire::monotonic_ns() + budget.as_nanos() as u64,
                ..Default::default()
            }))
            .await
            .map_err(|e| e.to_string())?;
        let response::Body::Stepped(r) = answer else {
            return Err(format!("unexpected answer to a step: {answer:?}"));
        };
        if k as u64 > WARM_AFTER_STEPS {
            times.push(r.cpu_time_ns as f64 / 1e6 / horizon);
        }
        plant.step(r.v, r.omega);
        previous = Some((obs, estimate));
    }
    Ok(times)
}
