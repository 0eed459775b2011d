//! The offline subcommands of `freepush-server`: `config`, `simulate`,
//! `plan`, `bench` and `demo`. JSON in on stdin, JSON out on stdout; bad
//! input is one line on stderr naming the field, with exit code 2.

use std::io::Read;
use std::time::{Duration, Instant};

use freepush_config::ProtoDefaults;
use freepush_model::{Control, State};
use freepush_plant::{Plant, PlantKind, PlantSettings};
use freepush_proto::latency::{Counts, Latencies};
use freepush_proto::names::ShortName;
use freepush_proto::v1 as pb;
use serde::{Deserialize, Serialize};

use crate::config::MpcMode;
use crate::controller::{Controller, ControllerTuning, StepOutput};
pub use crate::error::CliError;
use crate::sim::{run, RunLimits, RunOutcome, Scenario};
use crate::Config;

pub mod draws;

fn read_stdin() -> Result<String, CliError> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .map_err(|e| CliError::Runtime(format!("reading stdin: {e}")))?;
    Ok(text)
}

fn read_stdin_json<T: for<'de> Deserialize<'de>>() -> Result<T, CliError> {
    parse_json(&read_stdin()?)
}

/// Parses JSON, naming the path of a bad or unknown field.
pub fn parse_json<T: for<'de> Deserialize<'de>>(text: &str) -> Result<T, CliError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let e = freepush_config::json_error(e);
        if e.field.is_empty() {
            CliError::Input(format!("invalid input: {}", e.reason))
        } else {
            CliError::Input(e.to_string())
        }
    })
}

fn print_json<T: Serialize>(value: &T) -> Result<(), CliError> {
    print_text(&serde_json::to_string(value).map_err(|e| CliError::Runtime(e.to_string()))?)
}

fn print_text(text: &str) -> Result<(), CliError> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        // A closed pipe (`| head`) is the reader's choice, not a failure.
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(CliError::Runtime(format!("writing stdout: {e}")))
        }
        _ => Ok(()),
    }
}

/// The checked configuration of a partial `config` field.
fn resolve(config: Option<&pb::Config>, prefix: &str) -> Result<Config, CliError> {
    Config::from_proto(config, &ProtoDefaults::default()).map_err(|e| CliError::field(e, prefix))
}

fn check_finite(field: &str, values: &[f64]) -> Result<(), CliError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(CliError::Input(format!("{field}[{i}]: must be finite"))),
        None => Ok(()),
    }
}

/// `config`: a partial configuration on stdin, the complete effective one
/// (every default filled in) on stdout.
pub fn config() -> Result<(), CliError> {
    let text = read_stdin()?;
    let text = if text.trim().is_empty() { "{}" } else { &text };
    let config = Config::from_json(text).map_err(|e| CliError::field(e, ""))?;
    print_text(&config.to_json_pretty())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SimulateInput {
    #[serde(default)]
    config: Option<pb::Config>,
    x0: State,
    u: Vec<Control>,
    /// Defaults to the configuration's `mpc.dt`.
    dt: Option<f64>,
}

#[derive(Serialize)]
struct SimulateOutput {
    x: Vec<State>,
}

/// `simulate`: the states after each control, integrated accurately.
pub fn simulate() -> Result<(), CliError> {
    let input: SimulateInput = read_stdin_json()?;
    let config = resolve(input.config.as_ref(), "config")?;
    check_finite("x0", &input.x0)?;
    for (k, u) in input.u.iter().enumerate() {
        check_finite(&format!("u[{k}]"), u)?;
    }
    let dt = input.dt.unwrap_or(config.mpc.dt);
    if !(dt.is_finite() && dt > 0.0) {
        return Err(CliError::Input(format!(
            "dt: must be finite and > 0, got {dt}"
        )));
    }
    print_json(&SimulateOutput {
        x: config.model().simulate(&input.x0, &input.u, dt),
    })
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanInput {
    #[serde(default)]
    config: Option<pb::Config>,
    state: State,
    goal: [f64; 3],
}

#[derive(Serialize)]
struct PlanJson {
    x: Vec<State>,
    u: Vec<Control>,
}

#[derive(Serialize)]
struct PlanOutput {
    v: f64,
    omega: f64,
    status: String,
    source: String,
    iterations: u32,
    solves: u32,
    solve_ms: f64,
    cost: Option<f64>,
    adjusted: Vec<String>,
    plan: PlanJson,
}

/// `plan`: one cold-started solve.
pub fn plan() -> Result<(), CliError> {
    let input: PlanInput = read_stdin_json()?;
    let config = resolve(input.config.as_ref(), "config")?;
    check_finite("state", &input.state)?;
    check_finite("goal", &input.goal)?;
    let mut controller = Controller::new(config).map_err(|e| CliError::Runtime(e.to_string()))?;
    let out: StepOutput = controller
        .step(&input.state, input.goal)
        .map_err(|e| CliError::Runtime(e.to_string()))?;
    print_json(&PlanOutput {
        v: out.command.v,
        omega: out.command.omega,
        status: out.status.as_str().into(),
        source: crate::service::convert::command_source(out.source).short_name(),
        iterations: out.iterations,
        solves: out.solves,
        solve_ms: out.solve_time.as_secs_f64() * 1e3,
        cost: out.cost.is_finite().then_some(out.cost),
        adjusted: out
            .adjustments
            .iter()
            .map(|a| a.field.to_string())
            .collect(),
        plan: PlanJson {
            x: out.plan.states,
            u: out.plan.controls,
        },
    })
}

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
fn write_trace(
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

/// The name of a mode as in JSON (`free`, `stable`).
pub fn mode_name(mode: MpcMode) -> &'static str {
    match mode {
        MpcMode::Free => "free",
        MpcMode::Stable => "stable",
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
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

/// Loads a controller tuning file (partial JSON, `bench --tuning`), or the
/// defaults.
pub fn load_tuning(path: Option<&std::path::Path>) -> Result<ControllerTuning, CliError> {
    match path {
        None => Ok(ControllerTuning::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
            ControllerTuning::from_json(&text)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))
        }
    }
}

/// Loads a configuration file (partial JSON), or the defaults.
pub fn load_config(path: Option<&std::path::Path>) -> Result<Config, CliError> {
    match path {
        None => Ok(Config::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
            Config::from_json(&text).map_err(|e| CliError::Input(format!("{}: {e}", p.display())))
        }
    }
}

fn select_scenarios(config: &Config, names: &[String]) -> Result<Vec<Scenario>, CliError> {
    let model = config.model();
    let mut all = Scenario::reference(&model);
    all.extend(Scenario::paths(&model));
    all.extend(Scenario::sideways(&model));
    if names.is_empty() {
        return Ok(all);
    }
    // Goals between the reference distances only when named.
    all.extend(Scenario::between(&model));
    all.extend(Scenario::tight_paths(&model));
    names
        .iter()
        .map(|n| {
            all.iter().find(|s| &s.name == n).cloned().ok_or_else(|| {
                let known: Vec<_> = all.iter().map(|s| s.name.as_str()).collect();
                CliError::Input(format!(
                    "scenario: unknown `{n}`, expected one of {}",
                    known.join(", ")
                ))
            })
        })
        .collect()
}

/// One row set of the bench: a plant, with nominal or realistic sensing
/// and parameters.
#[derive(Debug, Clone)]
pub struct Row {
    pub plant: PlantKind,
    pub realistic: bool,
    /// The first seed of the realistic rows' draws: scenario number `i`
    /// draws its box and noise with seed `seed + i` (0: the recorded
    /// benchmarks').
    pub seed: u64,
    /// The physics plant's robot-face friction instead of its default
    /// (`bench --plant-contact-mu`).
    pub contact_mu: Option<f64>,
    /// Which draw of `bench --draws` this row belongs to (0 for the first;
    /// each draw runs on a controller of its own, as a separate run would).
    pub draw: usize,
}

impl Row {
    fn rows(&self) -> &'static str {
        if self.realistic {
            "realistic"
        } else {
            "nominal"
        }
    }

    /// The plant of scenario number `index`: the true box differs from the
    /// controller's by a draw of ±20 % mass and friction in realistic rows
    /// (seeded by the row's seed and the index, so every build and run sees
    /// the same boxes).
    fn plant(
        &self,
        config: &Config,
        scenario: &Scenario,
        index: usize,
    ) -> Result<Box<dyn Plant>, CliError> {
        self.settings(index)
            .build(
                &config.robot,
                &config.object,
                &scenario.start,
                config.mpc.dt,
            )
            .map_err(|e| CliError::field(e, "plant"))
    }

    fn settings(&self, index: usize) -> PlantSettings {
        let mut settings = if self.realistic {
            PlantSettings::realistic(self.plant, self.seed.wrapping_add(index as u64))
        } else {
            PlantSettings::nominal(self.plant)
        };
        if let Some(mu) = self.contact_mu {
            settings.physics.contact_mu = mu;
        }
        settings
    }

    /// The true box's floor friction in scenario number `index`.
    fn plant_mu(&self, config: &Config, index: usize) -> f64 {
        self.settings(index).mismatch.apply(&config.object).mu
    }

    /// The physics plant's robot-face friction (the same in every
    /// scenario); `None` on the model plant, which has none.
    fn plant_contact_mu(&self) -> Option<f64> {
        (self.plant == PlantKind::Physics).then(|| self.settings(0).physics.contact_mu)
    }
}

/// Seeds between the draws of `bench --draws`: draw `d` of the realistic
/// rows starts at `seed + DRAW_SPACING · d`, so no two draws share a box
/// (a draw's scenarios use the seeds after its first).
pub const DRAW_SPACING: u64 = 100;

/// Rows of `bench`: every plant asked for, each nominal and realistic,
/// the realistic ones drawn from `seed` on ([`Row::seed`]), `draws` times
/// ([`DRAW_SPACING`] apart; the nominal rows, which draw nothing, once).
pub fn rows(plants: &[PlantKind], realistic: Option<bool>, seed: u64, draws: usize) -> Vec<Row> {
    let mut out = Vec::new();
    for draw in 0..draws.max(1) {
        for &plant in plants {
            for r in [false, true] {
                if realistic.is_none_or(|want| want == r) && (r || draw == 0) {
                    out.push(Row {
                        plant,
                        realistic: r,
                        seed: seed.wrapping_add(DRAW_SPACING * draw as u64),
                        contact_mu: None,
                        draw,
                    });
                }
            }
        }
    }
    out
}

/// Where `bench` reports: a table or one JSON object on stdout, and
/// optionally every step to `trace` (one JSON object per
/// line).
pub struct BenchOutput<'a> {
    pub json: bool,
    pub trace: Option<&'a mut dyn std::io::Write>,
}

/// Whether `bench` starts cold steps from templates, and whether it seeds
/// them first ([`Controller::seed_templates`]).
#[derive(Debug, Clone, Copy)]
pub struct TemplateUse {
    pub on: bool,
    pub seeded: bool,
}

/// The controller `bench` runs: its configuration, its tuning (`--tuning`)
/// and its use of templates.
#[derive(Debug, Clone)]
pub struct BenchController {
    pub config: Config,
    pub tuning: ControllerTuning,
    pub templates: TemplateUse,
}

/// `bench`: the reference scenarios in closed loop on each row set, with
/// latency figures, in each of `modes` (none: the configuration's own).
pub fn bench(
    controller: BenchController,
    rows: &[Row],
    names: &[String],
    modes: &[MpcMode],
    limits: RunLimits,
    output: BenchOutput<'_>,
) -> Result<(), CliError> {
    let BenchController {
        config,
        tuning,
        templates,
    } = controller;
    let BenchOutput { json, mut trace } = output;
    let scenarios = select_scenarios(&config, names)?;
    let modes = if modes.is_empty() {
        vec![config.mpc.mode]
    } else {
        modes.to_vec()
    };
    let mut reports = Vec::new();
    let mut cold = Latencies::new();
    let (mut cold_rollout, mut cold_template) = (Latencies::new(), Latencies::new());
    let mut seeding = Vec::new();
    let draws = rows.iter().map(|r| r.draw + 1).max().unwrap_or(0);
    for (draw, &mode) in (0..draws).flat_map(|d| modes.iter().map(move |m| (d, m))) {
        let mut config = config.clone();
        config.mpc.mode = mode;
        // A setting the mode refuses is the caller's (--mode with --config).
        config
            .validate()
            .map_err(|e| CliError::Input(format!("--mode {}: {e}", mode_name(mode))))?;
        let mut controller = Controller::with_tuning(config.clone(), tuning)
            .map_err(|e| CliError::Runtime(e.to_string()))?;
        controller.use_templates(templates.on);
        if templates.seeded {
            let started = Instant::now();
            let kept = controller
                .seed_templates()
                .map_err(|e| CliError::Runtime(e.to_string()))?;
            let took_ms = ms(started.elapsed());
            seeding.push(Seeding { kept, took_ms });
            if !json {
                eprintln!("seeded {kept} templates in {took_ms:.0} ms");
            }
        }
        for row in rows.iter().filter(|r| r.draw == draw) {
            for (index, scenario) in scenarios.iter().enumerate() {
                if !json {
                    eprintln!(
                        "running {} on the {} plant ({}), {} pushing …",
                        scenario.name,
                        row.plant.as_str(),
                        row.rows(),
                        mode_name(mode)
                    );
                }
                let mut plant = row.plant(&config, scenario, index)?;
                let out = run(&mut controller, plant.as_mut(), scenario, limits, |_, _| {})
                    .map_err(|e| CliError::Runtime(e.to_string()))?;
                if let Some(trace) = trace.as_deref_mut() {
                    write_trace(trace, &out, row, mode)?;
                }
                let report = report_of(
                    &out,
                    row,
                    mode,
                    scenario,
                    &config,
                    row.plant_mu(&config, index),
                );
                cold.record_ms(report.cold_solve_ms);
                if report.cold_templated {
                    cold_template.record_ms(report.cold_solve_ms);
                } else {
                    cold_rollout.record_ms(report.cold_solve_ms);
                }
                reports.push(report);
            }
        }
    }
    let median = |l: &Latencies| (l.count() > 0).then(|| l.quantile_ms(0.5));
    let row_summaries = summaries(&reports);
    let over_draws = draws::over_draws(&reports, &row_summaries);
    let report = BenchReport {
        cold_solve_ms: cold.quantile_ms(0.5),
        cold_rollout_ms: median(&cold_rollout),
        cold_template_ms: median(&cold_template),
        seeded_templates: seeding,
        scenarios: reports,
        horizon: config.mpc.horizon,
        hessian: config.mpc.hessian,
        linear_solver: config.mpc.linear_solver,
        seed: rows.first().map_or(0, |r| r.seed),
        draws,
        summaries: row_summaries,
        over_draws,
    };
    if json {
        return print_json(&report);
    }
    println!(
        "horizon {}, hessian {:?}, linear solver {:?}; warm-started solve times in ms",
        report.horizon, report.hessian, report.linear_solver
    );
    println!(
        "{:28} {:>7} {:>9} {:>6} {:>7} {:>8} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>5} {:>5} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6}",
        "scenario",
        "plant",
        "rows",
        "mode",
        "reached",
        "error_m",
        "time_s",
        "ratio",
        "steps",
        "p50",
        "p99",
        "max",
        "it_p50",
        "it_mx",
        "miss",
        "srv_max",
        "lat_rms",
        "lat_max",
        "travel",
        "mu",
        "mu_est"
    );
    for r in &report.scenarios {
        let metres = |m: Option<f64>| m.map_or("-".to_string(), |m| format!("{m:.3}"));
        println!(
            "{:28} {:>7} {:>9} {:>6} {:>7} {:>8.3} {:>7.1} {:>6.2} {:>6} {:>6.2} {:>6.2} {:>6.2} {:>6} {:>5} {:>5} {:>7.1} {:>7} {:>7} {:>7.3} {:>6.3} {:>6}",
            r.name,
            r.plant,
            r.rows,
            r.mode,
            r.reached,
            r.final_error_m,
            r.sim_time_s,
            r.time_ratio,
            r.solves,
            r.solve_ms.p50,
            r.solve_ms.p99,
            r.solve_ms.max,
            r.iterations.p50,
            r.iterations.max,
            r.deadline_misses,
            r.max_server_time_ms,
            metres(r.lateral_rmse_m),
            metres(r.lateral_max_m),
            r.box_travel_m,
            r.plant_mu,
            metres(r.friction_mu_estimate)
        );
    }
    let part =
        |m: Option<f64>, n: u64| m.map_or("none".to_string(), |m| format!("{m:.2} ms ({n})"));
    println!(
        "cold first step (median over scenarios): {:.2} ms; from a rollout {}, from a template {}",
        report.cold_solve_ms,
        part(report.cold_rollout_ms, cold_rollout.count()),
        part(report.cold_template_ms, cold_template.count()),
    );
    if !report.summaries.is_empty() {
        println!("pose goals within {SUMMARY_BEARING_DEG}° of the box's heading:");
    }
    for s in &report.summaries {
        let ratio = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{r:.2}"));
        let seed = s.seed.map_or(String::new(), |d| format!(" seed {d}"));
        println!(
            "  {} {} {}{}: {}/{} reached, time ratio median {} max {}, new routes {}, longest step {:.1} ms",
            s.plant,
            s.rows,
            s.mode,
            seed,
            s.reached,
            s.scenarios,
            ratio(s.median_time_ratio),
            ratio(s.max_time_ratio),
            s.reroutes,
            s.max_server_time_ms
        );
    }
    if report.draws > 1 {
        draws::print_table(&report.over_draws);
    }
    Ok(())
}

/// `demo`: one closed-loop scenario on `row`'s plant, with progress and
/// the outcome.
pub fn demo(config: Config, row: &Row, scenario: &str) -> Result<bool, CliError> {
    let scenario = select_scenarios(&config, &[scenario.to_string()])?.remove(0);
    let mut plant = row.plant(&config, &scenario, 0)?;
    let mut controller =
        Controller::new(config.clone()).map_err(|e| CliError::Runtime(e.to_string()))?;
    println!(
        "demo `{}` on the {} plant ({}): push the {:.3} x {:.3} m box to ({:.2}, {:.2}); MPC N = {}, dt = {} s",
        scenario.name,
        row.plant.as_str(),
        row.rows(),
        config.object.depth,
        config.object.width,
        scenario.goal[0],
        scenario.goal[1],
        config.mpc.horizon,
        config.mpc.dt
    );
    let limits = RunLimits::default();
    let steps_per_report = (1.0 / config.mpc.dt).round().max(1.0) as usize;
    let out = run(&mut controller, plant.as_mut(), &scenario, limits, |r, error| {
        let k = (r.time / config.mpc.dt).round() as usize;
        if k.is_multiple_of(steps_per_report) {
            println!(
                "t = {:5.1} s  object ({:6.3}, {:6.3})  to goal {:.3} m  v {:.3} m/s  ω {:+.3} rad/s  f_n {:5.2} N  {} in {:.1} ms{}{}",
                r.time,
                r.object[0],
                r.object[1],
                error,
                r.output.command.v,
                r.output.command.omega,
                r.push_force(),
                r.output.status,
                ms(r.output.solve_time),
                if r.output.stalled { "  stalled" } else { "" },
                r.lateral_error
                    .map(|e| format!("  lateral {e:.3} m"))
                    .unwrap_or_default()
            );
        }
    })
    .map_err(|e| CliError::Runtime(e.to_string()))?;
    let report = report_of(
        &out,
        row,
        config.mpc.mode,
        &scenario,
        &config,
        row.plant_mu(&config, 0),
    );
    println!(
        "{}: final error {:.3} m after {:.1} s simulated (time ratio {:.2}); {} steps, warm solve p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; {} deadline misses",
        if out.reached { "REACHED" } else { "NOT REACHED" },
        out.final_error,
        out.sim_time,
        report.time_ratio,
        report.solves,
        report.solve_ms.p50,
        report.solve_ms.p99,
        report.solve_ms.max,
        report.deadline_misses
    );
    if let (Some(rmse), Some(max)) = (report.lateral_rmse_m, report.lateral_max_m) {
        println!("lateral error to the path: RMSE {rmse:.3} m, max {max:.3} m");
    }
    println!(
        "actuation delay planned for: {} period(s) (mpc.delay_periods, estimated online unless mpc.estimate_delay is false)",
        report.delay_periods
    );
    Ok(out.reached)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_errors_name_the_field_path() {
        let e = parse_json::<PlanInput>(
            r#"{"config": {"mpc": {"horizn": 3}}, "state": [0,0,0,0,0,0,0,0,0], "goal": [1,0,0]}"#,
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("config.mpc"), "{e}");
        assert!(e.to_string().contains("horizn"), "{e}");
        let e = parse_json::<PlanInput>(r#"{"state": [0,0], "goal": [1,0,0]}"#).unwrap_err();
        assert!(e.to_string().starts_with("state"), "{e}");
        assert_eq!(e.exit_code(), 2);
    }

    #[test]
    fn goals_between_the_reference_distances_run_only_when_named() {
        let config = Config::default();
        let all = select_scenarios(&config, &[]).unwrap();
        assert_eq!(all.len(), 18);
        assert!(all
            .iter()
            .all(|s| !s.name.ends_with("_1.75m") && !s.name.ends_with("_2.25m")));
        let named = select_scenarios(
            &config,
            &["right45_2.25m".to_string(), "straight_1.75m".to_string()],
        )
        .unwrap();
        let model = config.model();
        assert!((named[0].distance(&model) - 2.25).abs() < 1e-9);
        assert!((named[1].distance(&model) - 1.75).abs() < 1e-9);
        // To the right: the goal lies at negative y from the box.
        let start = model.object_pose(&named[0].start);
        assert!(named[0].goal[1] < start[1] - 1.0, "{:?}", named[0].goal);
    }

    #[test]
    fn the_sideways_goals_come_last_and_sit_beside_the_box() {
        let config = Config::default();
        let all = select_scenarios(&config, &[]).unwrap();
        let names: Vec<_> = all.iter().map(|s| s.name.as_str()).collect();
        // The reference scenarios keep their places (realistic rows draw
        // their box by the index).
        assert_eq!(names[0], "straight_1.5m");
        assert_eq!(names[4], "offset_d0.25_straight_1.0m");
        assert_eq!(
            &names[13..],
            [
                "s_curve",
                "quarter_circle",
                "sideways_0.6m_left",
                "sideways_0.6m_right",
                "behind_1.5m"
            ]
        );
        let start = config.model().object_pose(&all[15].start);
        for (scenario, side) in [(&all[15], 1.0), (&all[16], -1.0)] {
            let g = scenario.goal;
            assert!((g[0] - start[0]).abs() < 1e-12, "{g:?}");
            assert!((g[1] - start[1] - side * 0.6).abs() < 1e-12, "{g:?}");
        }
        let g = all[17].goal;
        assert!((g[0] - (start[0] - 1.5)).abs() < 1e-12 && (g[1] - start[1]).abs() < 1e-12);
    }

    #[test]
    fn rows_cover_each_plant_nominal_then_realistic() {
        let r = rows(&[PlantKind::Physics, PlantKind::Model], None, 0, 1);
        let names: Vec<_> = r.iter().map(|r| (r.plant.as_str(), r.rows())).collect();
        assert_eq!(
            names,
            [
                ("physics", "nominal"),
                ("physics", "realistic"),
                ("model", "nominal"),
                ("model", "realistic")
            ]
        );
        assert_eq!(rows(&[PlantKind::Model], Some(true), 0, 1).len(), 1);
    }

    #[test]
    fn draws_repeat_the_realistic_rows_100_seeds_apart_and_the_nominal_ones_not() {
        let r = rows(&[PlantKind::Physics, PlantKind::Model], None, 5, 3);
        let got: Vec<_> = r
            .iter()
            .map(|r| (r.draw, r.plant.as_str(), r.rows(), r.seed))
            .collect();
        assert_eq!(
            got,
            [
                (0, "physics", "nominal", 5),
                (0, "physics", "realistic", 5),
                (0, "model", "nominal", 5),
                (0, "model", "realistic", 5),
                (1, "physics", "realistic", 105),
                (1, "model", "realistic", 105),
                (2, "physics", "realistic", 205),
                (2, "model", "realistic", 205),
            ]
        );
    }

    #[test]
    fn realistic_rows_draw_each_scenario_from_the_seed_on() {
        let config = Config::default();
        let realistic = |seed| rows(&[PlantKind::Model], Some(true), seed, 1).remove(0);
        let (a, b) = (realistic(0), realistic(100));
        assert_eq!(a.settings(3).mismatch.seed, 3);
        assert_eq!(b.settings(3).mismatch.seed, 103);
        assert_eq!(b.settings(3).sensing.seed, 103);
        // Another seed, another box; the same seed, the same box.
        assert_ne!(a.plant_mu(&config, 3), b.plant_mu(&config, 3));
        assert_eq!(b.plant_mu(&config, 3), realistic(100).plant_mu(&config, 3));
        // Nominal rows draw nothing.
        let nominal = rows(&[PlantKind::Model], Some(false), 100, 1).remove(0);
        assert_eq!(nominal.plant_mu(&config, 3), config.object.mu);
    }

    #[test]
    fn a_plant_contact_mu_reaches_every_row_s_physics_plant() {
        let default = freepush_plant::PhysicsSettings::default().contact_mu;
        for mut row in rows(&[PlantKind::Physics], None, 0, 1) {
            assert_eq!(row.settings(2).physics.contact_mu, default);
            row.contact_mu = Some(0.3);
            assert_eq!(row.settings(2).physics.contact_mu, 0.3);
            assert_eq!(row.plant_contact_mu(), Some(0.3), "and the report says so");
            // The rest of the row's plant stays as it was.
            let (mut with, without) = (row.settings(2), {
                row.contact_mu = None;
                row.settings(2)
            });
            with.physics.contact_mu = without.physics.contact_mu;
            assert_eq!(with, without);
        }
        assert_eq!(
            rows(&[PlantKind::Model], None, 0, 1)[0].plant_contact_mu(),
            None
        );
    }
}
