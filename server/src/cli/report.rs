//! What `bench` reports of a run (`ScenarioReport`, its trace records)
//! and of a row set (`RowSummary`, `BenchReport`).

use freepush_model::State;
use freepush_proto::latency::{Counts, Latencies};
use freepush_proto::names::ShortName;
use serde::Serialize;

use super::{draws, mode_name, ms, CliError, Row};
use crate::config::MpcMode;
use crate::sim::{RunOutcome, Scenario};
use crate::Config;

#[derive(Serialize, Clone, Copy)]
pub struct Latency {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

#[derive(Serialize, Clone, Copy)]
pub struct Iterations {
    pub p50: f64,
    pub max: f64,
}

#[derive(Serialize)]
pub struct ScenarioReport {
    pub name: String,
    /// `physics` or `model`.
    pub plant: String,
    /// `nominal` (perfect sensing, the controller's parameters) or
    /// `realistic` (pose noise, no twist, one period of delay, mass and
    /// friction drawn ±20 %).
    pub rows: String,
    /// `free` or `stable` (`mpc.mode`).
    pub mode: String,
    /// Realistic rows: the draw's first seed ([`Row::seed`]; `bench
    /// --draws`); null for nominal rows, which draw nothing.
    pub seed: Option<u64>,
    pub reached: bool,
    pub final_error_m: f64,
    pub sim_time_s: f64,
    /// Time to the goal over the straight-line time at v_max.
    pub time_ratio: f64,
    /// Control steps.
    pub solves: usize,
    /// Ipopt solves in all (restarts make more than one per step).
    pub ipopt_solves: u64,
    pub deadline_misses: usize,
    pub fallbacks: usize,
    /// Steps at which the observed box had come no closer to the goal for
    /// a second although short of it.
    pub stalled_steps: usize,
    /// New routes the goal was given after the box stalled under the
    /// terminal cost (the controller's recovery; at most two).
    pub reroutes: usize,
    /// Solver wall time of the warm-started steps (all but the first), ms.
    pub solve_ms: Latency,
    pub iterations: Iterations,
    /// Solver wall time of the first, cold step, ms.
    pub cold_solve_ms: f64,
    /// Ipopt iterations of the first step.
    pub cold_iterations: u32,
    /// Whether the first step began from a cold-start template (of an
    /// earlier scenario of the same bench run) instead of a rollout.
    pub cold_templated: bool,
    /// Longest observation-to-command time of any step, ms (what the
    /// service reports as `server_time_us`, less transport).
    pub max_server_time_ms: f64,
    /// Pose goals: the goal's bearing from the box's start heading,
    /// degrees, left positive (null for paths).
    pub bearing_deg: Option<f64>,
    /// Path scenarios: RMSE of the true box's lateral error to the path
    /// over the run, m (null for pose goals).
    pub lateral_rmse_m: Option<f64>,
    /// Path scenarios: its maximum, m.
    pub lateral_max_m: Option<f64>,
    /// Arc length travelled by the true box, m.
    pub box_travel_m: f64,
    /// That over the distance the box had to go (the straight line to a
    /// pose goal, a path's length).
    pub travel_ratio: f64,
    /// Pose goals: the length of the new routes the goal was given, m.
    pub reroute_travel_m: f64,
    /// The goal was given up after a miss: why (`stopped`, `travel_limit`,
    /// `reroutes_exhausted`; null otherwise). The run ended there.
    pub miss: Option<&'static str>,
    /// The true box's floor friction μ_g (the controller's `object.mu` in
    /// nominal rows, a draw within ±20 % of it in realistic ones).
    pub plant_mu: f64,
    /// The physics plant's robot-face friction (`bench
    /// --plant-contact-mu`; null on the model plant).
    pub plant_contact_mu: Option<f64>,
    /// With online friction adaptation on: the controller's estimate of
    /// μ_g at the last step (null when off).
    pub friction_mu_estimate: Option<f64>,
    /// The actuation delay the last step planned for, periods (the online
    /// estimate with `mpc.estimate_delay`).
    pub delay_periods: usize,
}

/// One control step of a bench run, as `bench --trace` writes it (one JSON
/// object per line): what a per-step look at a scenario needs (where the
/// slow steps are, what the plan commanded, when the box moved).
#[derive(Serialize)]
struct TraceRecord<'a> {
    scenario: &'a str,
    plant: &'a str,
    rows: &'a str,
    mode: &'a str,
    /// Simulated time of the observation, s.
    t: f64,
    /// The true box pose `[x, y, θ]`.
    object: [f64; 3],
    /// The state the controller planned from `[x, y, θ, v, ω, φ, d, φ̇, ḋ]`.
    state: State,
    /// The command sent `(v, ω)`.
    v: f64,
    omega: f64,
    source: String,
    status: &'static str,
    iterations: u32,
    solves: u32,
    restarted: bool,
    templated: bool,
    stalled: bool,
    rerouted: bool,
    deadline_missed: bool,
    solve_ms: f64,
    /// Observation to command, ms.
    step_ms: f64,
    /// Path scenarios: the true box's distance to the path, m.
    lateral_error_m: Option<f64>,
    delay_periods: usize,
}

/// Writes the steps of `out` to `trace`, one JSON object per line.
pub(super) fn write_trace(
    trace: &mut dyn std::io::Write,
    out: &RunOutcome,
    row: &Row,
    mode: MpcMode,
) -> Result<(), CliError> {
    for s in &out.steps {
        let record = TraceRecord {
            scenario: &out.name,
            plant: row.plant.as_str(),
            rows: row.rows(),
            mode: mode_name(mode),
            t: s.time,
            object: s.object,
            state: s.state,
            v: s.output.command.v,
            omega: s.output.command.omega,
            source: crate::service::convert::command_source(s.output.source).short_name(),
            status: s.output.status.as_str(),
            iterations: s.output.iterations,
            solves: s.output.solves,
            restarted: s.output.restarted,
            templated: s.output.templated,
            stalled: s.output.stalled,
            rerouted: s.output.rerouted,
            deadline_missed: s.output.deadline_missed,
            solve_ms: ms(s.output.solve_time),
            step_ms: ms(s.step_time),
            lateral_error_m: s.lateral_error,
            delay_periods: s.output.delay_periods,
        };
        serde_json::to_writer(&mut *trace, &record)
            .map_err(std::io::Error::from)
            .and_then(|()| trace.write_all(b"\n"))
            .map_err(|e| CliError::Runtime(format!("writing the trace: {e}")))?;
    }
    Ok(())
}

#[derive(Serialize)]
pub struct BenchReport {
    pub scenarios: Vec<ScenarioReport>,
    /// Median over the scenarios of the cold first step, ms.
    pub cold_solve_ms: f64,
    /// The same median over the first steps that began from a rollout,
    /// and over those that began from a template (null if none did).
    pub cold_rollout_ms: Option<f64>,
    pub cold_template_ms: Option<f64>,
    /// The templates seeded before the scenarios, one entry per mode
    /// (empty with `--no-seed-templates` or `--no-templates`).
    pub seeded_templates: Vec<Seeding>,
    pub horizon: usize,
    pub hessian: crate::HessianStrategy,
    pub linear_solver: crate::config::LinearSolver,
    /// The first seed of the realistic rows' draws ([`Row::seed`]).
    pub seed: u64,
    /// Draws of the realistic rows (`--draws`).
    pub draws: usize,
    /// Per plant, rows, mode and draw: the figures of its pose goals
    /// within [`SUMMARY_BEARING_DEG`] of the box's heading.
    pub summaries: Vec<RowSummary>,
    /// Per plant, rows and mode: each scenario and the row summary over
    /// the draws, median and worst ([`draws::OverDraws`]).
    pub over_draws: Vec<draws::OverDraws>,
}

/// Pose goals up to this far off the box's heading, degrees, make a
/// [`RowSummary`] (issue 8's bar is on them; sideways and behind goals
/// need a loop and have a bar of their own).
pub const SUMMARY_BEARING_DEG: f64 = 60.0;

/// One plant, rows and mode of a bench run, over its pose goals within
/// [`SUMMARY_BEARING_DEG`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RowSummary {
    pub plant: String,
    pub rows: String,
    pub mode: String,
    /// The draw's first seed (realistic rows), as [`ScenarioReport::seed`].
    pub seed: Option<u64>,
    /// Pose goals within the bearing.
    pub scenarios: usize,
    pub reached: usize,
    /// Median and largest time ratio of those reached (null if none was).
    pub median_time_ratio: Option<f64>,
    pub max_time_ratio: Option<f64>,
    /// New routes over those goals.
    pub reroutes: usize,
    /// Longest observation-to-command time of any of their steps, ms.
    pub max_server_time_ms: f64,
}

/// The [`RowSummary`] of each plant, rows, mode and draw of `reports`, in the
/// order they first appear; one with no pose goal within the bearing
/// makes none.
pub fn summaries(reports: &[ScenarioReport]) -> Vec<RowSummary> {
    let mut out: Vec<(RowSummary, Vec<f64>)> = Vec::new();
    let within = |r: &&ScenarioReport| {
        r.bearing_deg
            .is_some_and(|b| b.abs() <= SUMMARY_BEARING_DEG + 1e-6)
    };
    for r in reports.iter().filter(within) {
        let at = out.iter().position(|(s, _)| {
            (&s.plant, &s.rows, &s.mode, s.seed) == (&r.plant, &r.rows, &r.mode, r.seed)
        });
        let (summary, ratios) = match at {
            Some(i) => &mut out[i],
            None => {
                out.push((
                    RowSummary {
                        plant: r.plant.clone(),
                        rows: r.rows.clone(),
                        mode: r.mode.clone(),
                        seed: r.seed,
                        scenarios: 0,
                        reached: 0,
                        median_time_ratio: None,
                        max_time_ratio: None,
                        reroutes: 0,
                        max_server_time_ms: 0.0,
                    },
                    Vec::new(),
                ));
                out.last_mut().expect("just pushed")
            }
        };
        summary.scenarios += 1;
        summary.reroutes += r.reroutes;
        summary.max_server_time_ms = summary.max_server_time_ms.max(r.max_server_time_ms);
        if r.reached {
            summary.reached += 1;
            ratios.push(r.time_ratio);
        }
    }
    out.into_iter()
        .map(|(mut summary, mut ratios)| {
            ratios.sort_by(f64::total_cmp);
            let n = ratios.len();
            summary.median_time_ratio =
                (n > 0).then(|| 0.5 * (ratios[(n - 1) / 2] + ratios[n / 2]));
            summary.max_time_ratio = ratios.last().copied();
            summary
        })
        .collect()
}

/// One [`Controller::seed_templates`] of `bench`: templates kept, and the
/// time it took, ms.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Seeding {
    pub kept: usize,
    pub took_ms: f64,
}

/// The figures of one run of `scenario` in `mode` under `config`, whose
/// model and `robot.v_max` give the scenario's distance, its bearing and
/// the time ratio.
pub fn report_of(
    out: &RunOutcome,
    row: &Row,
    mode: MpcMode,
    scenario: &Scenario,
    config: &Config,
    plant_mu: f64,
) -> ScenarioReport {
    let model = config.model();
    let (distance, v_max) = (scenario.distance(&model), config.robot.v_max);
    let mut warm = Latencies::new();
    let mut iters = Counts::default();
    for s in out.steps.iter().skip(1) {
        warm.record(s.output.solve_time);
        iters.record(u64::from(s.output.iterations));
    }
    let lateral = out.lateral_error();
    ScenarioReport {
        bearing_deg: scenario.bearing_deg(&model),
        lateral_rmse_m: lateral.map(|l| l.0),
        lateral_max_m: lateral.map(|l| l.1),
        name: out.name.clone(),
        plant: row.plant.as_str().into(),
        rows: row.rows().into(),
        mode: mode_name(mode).into(),
        seed: row.realistic.then_some(row.seed),
        reached: out.reached,
        box_travel_m: out.box_travel(),
        travel_ratio: out.box_travel() / distance,
        reroute_travel_m: out.steps.last().map_or(0.0, |s| s.output.reroute_travel),
        miss: out.miss.map(crate::controller::Miss::as_str),
        plant_mu,
        plant_contact_mu: row.plant_contact_mu(),
        friction_mu_estimate: out.steps.last().and_then(|s| s.output.friction_mu),
        delay_periods: out.steps.last().map_or(0, |s| s.output.delay_periods),
        final_error_m: out.final_error,
        sim_time_s: out.sim_time,
        time_ratio: out.sim_time / (distance / v_max),
        solves: out.steps.len(),
        ipopt_solves: out.steps.iter().map(|s| s.output.solves as u64).sum(),
        deadline_misses: out
            .steps
            .iter()
            .filter(|s| s.output.deadline_missed)
            .count(),
        fallbacks: out
            .steps
            .iter()
            .filter(|s| s.output.source != crate::CommandSource::Plan)
            .count(),
        stalled_steps: out.steps.iter().filter(|s| s.output.stalled).count(),
        reroutes: out.steps.iter().filter(|s| s.output.rerouted).count(),
        solve_ms: Latency {
            p50: warm.quantile_ms(0.50),
            p90: warm.quantile_ms(0.90),
            p99: warm.quantile_ms(0.99),
            max: warm.quantile_ms(1.0),
        },
        iterations: Iterations {
            p50: iters.quantile(0.5),
            max: iters.max(),
        },
        cold_solve_ms: out
            .steps
            .first()
            .map(|s| ms(s.output.solve_time))
            .unwrap_or(f64::NAN),
        cold_iterations: out.steps.first().map_or(0, |s| s.output.iterations),
        cold_templated: out.steps.first().is_some_and(|s| s.output.templated),
        max_server_time_ms: out
            .steps
            .iter()
            .map(|s| ms(s.step_time))
            .fold(0.0, f64::max),
    }
}
