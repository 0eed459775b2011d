//! The offline subcommands of `freepush-server`: `simulate`, `plan`,
//! `bench` and `demo`. JSON in on stdin, JSON out on stdout; bad input is
//! one line on stderr naming the field, with exit code 2.

use std::io::Read;
use std::time::Duration;

use freepush_model::{Control, State};
use serde::{Deserialize, Serialize};

use crate::controller::{Controller, StepOutput};
use crate::sim::{run, Plant, RunLimits, RunOutcome, Scenario};
use crate::Config;

/// A failure of a command, with the exit code it maps to.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad input: exit code 2.
    #[error("{0}")]
    Input(String),
    /// Anything else: exit code 1.
    #[error("{0}")]
    Runtime(String),
}

impl CliError {
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::Input(_) => 2,
            CliError::Runtime(_) => 1,
        }
    }
}

fn read_stdin_json<T: for<'de> Deserialize<'de>>() -> Result<T, CliError> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .map_err(|e| CliError::Runtime(format!("reading stdin: {e}")))?;
    parse_json(&text)
}

/// Parses JSON, naming the path of a bad or unknown field.
pub fn parse_json<T: for<'de> Deserialize<'de>>(text: &str) -> Result<T, CliError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if path == "." || path.is_empty() {
            CliError::Input(format!("invalid input: {inner}"))
        } else {
            CliError::Input(format!("{path}: {inner}"))
        }
    })
}

fn print_json<T: Serialize>(value: &T) -> Result<(), CliError> {
    use std::io::Write;
    let text = serde_json::to_string(value).map_err(|e| CliError::Runtime(e.to_string()))?;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        // A closed pipe (`| head`) is the reader's choice, not a failure.
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(CliError::Runtime(format!("writing stdout: {e}")))
        }
        _ => Ok(()),
    }
}

fn check_config(config: &Config, prefix: &str) -> Result<(), CliError> {
    config
        .validate()
        .map_err(|e| CliError::Input(format!("{prefix}{}: {}", e.field, e.reason)))
}

fn check_finite(field: &str, values: &[f64]) -> Result<(), CliError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(CliError::Input(format!("{field}[{i}]: must be finite"))),
        None => Ok(()),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SimulateInput {
    #[serde(default)]
    config: Config,
    x0: State,
    u: Vec<Control>,
    /// Defaults to the configuration's `mpc.dt`.
    dt: Option<f64>,
}

#[derive(Serialize)]
struct SimulateOutput {
    x: Vec<State>,
}

/// Relative tolerance of the adaptive integrator used by `simulate`.
pub const SIMULATE_TOLERANCE: f64 = 1e-12;

/// `simulate`: the states after each control, integrated accurately.
pub fn simulate() -> Result<(), CliError> {
    let input: SimulateInput = read_stdin_json()?;
    check_config(&input.config, "config.")?;
    check_finite("x0", &input.x0)?;
    for (k, u) in input.u.iter().enumerate() {
        check_finite(&format!("u[{k}]"), u)?;
    }
    let dt = input.dt.unwrap_or(input.config.mpc.dt);
    if !(dt.is_finite() && dt > 0.0) {
        return Err(CliError::Input(format!(
            "dt: must be finite and > 0, got {dt}"
        )));
    }
    let model = input.config.model();
    let mut x = input.x0;
    let mut out = Vec::with_capacity(input.u.len());
    for u in &input.u {
        x = model.integrate(&x, u, dt, SIMULATE_TOLERANCE);
        out.push(x);
    }
    print_json(&SimulateOutput { x: out })
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanInput {
    #[serde(default)]
    config: Config,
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

/// Snake-case name of a solver status, as in JSON output.
pub fn status_name(status: crate::Status) -> &'static str {
    use crate::Status::*;
    match status {
        Converged => "converged",
        Acceptable => "acceptable",
        DeadlineReached => "deadline_reached",
        IterationLimit => "iteration_limit",
        Infeasible => "infeasible",
        Failed => "failed",
    }
}

fn source_name(source: crate::CommandSource) -> &'static str {
    match source {
        crate::CommandSource::Plan => "plan",
        crate::CommandSource::PreviousPlan => "previous_plan",
        crate::CommandSource::Stop => "stop",
    }
}

/// `plan`: one cold-started solve.
pub fn plan() -> Result<(), CliError> {
    let input: PlanInput = read_stdin_json()?;
    check_config(&input.config, "config.")?;
    check_finite("state", &input.state)?;
    check_finite("goal", &input.goal)?;
    let mut controller =
        Controller::new(input.config).map_err(|e| CliError::Runtime(e.to_string()))?;
    let out: StepOutput = controller
        .step(&input.state, input.goal)
        .map_err(|e| CliError::Runtime(e.to_string()))?;
    print_json(&PlanOutput {
        v: out.command.v,
        omega: out.command.omega,
        status: status_name(out.status).into(),
        source: source_name(out.source).into(),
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

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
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
    pub reached: bool,
    pub final_error_m: f64,
    pub sim_time_s: f64,
    /// Control steps, each one warm-started MPC step.
    pub solves: usize,
    /// Ipopt solves in all (restarts make more than one per step).
    pub ipopt_solves: u64,
    pub deadline_misses: usize,
    pub fallbacks: usize,
    /// Solver wall time of the warm-started steps (all but the first), ms.
    pub solve_ms: Latency,
    pub iterations: Iterations,
    /// Solver wall time of the first, cold step, ms.
    pub cold_solve_ms: f64,
}

#[derive(Serialize)]
pub struct BenchReport {
    pub scenarios: Vec<ScenarioReport>,
    /// Median over the scenarios of the cold first step, ms.
    pub cold_solve_ms: f64,
    pub horizon: usize,
    pub hessian: crate::HessianStrategy,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

pub fn report_of(out: &RunOutcome) -> ScenarioReport {
    let mut warm: Vec<f64> = out
        .steps
        .iter()
        .skip(1)
        .map(|s| ms(s.output.solve_time))
        .collect();
    warm.sort_by(f64::total_cmp);
    let mut iters: Vec<f64> = out
        .steps
        .iter()
        .skip(1)
        .map(|s| s.output.iterations as f64)
        .collect();
    iters.sort_by(f64::total_cmp);
    ScenarioReport {
        name: out.name.clone(),
        reached: out.reached,
        final_error_m: out.final_error,
        sim_time_s: out.sim_time,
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
        solve_ms: Latency {
            p50: percentile(&warm, 50.0),
            p90: percentile(&warm, 90.0),
            p99: percentile(&warm, 99.0),
            max: warm.last().copied().unwrap_or(f64::NAN),
        },
        iterations: Iterations {
            p50: percentile(&iters, 50.0),
            max: iters.last().copied().unwrap_or(f64::NAN),
        },
        cold_solve_ms: out
            .steps
            .first()
            .map(|s| ms(s.output.solve_time))
            .unwrap_or(f64::NAN),
    }
}

/// Loads a configuration file (JSON), or the defaults.
pub fn load_config(path: Option<&std::path::Path>) -> Result<Config, CliError> {
    let config = match path {
        None => Config::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CliError::Input(format!("{}: {e}", p.display())))?;
            parse_json(&text)?
        }
    };
    check_config(&config, "")?;
    Ok(config)
}

fn select_scenarios(config: &Config, names: &[String]) -> Result<Vec<Scenario>, CliError> {
    let all = Scenario::reference(&config.model());
    if names.is_empty() {
        return Ok(all);
    }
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

/// `bench`: the reference scenarios in closed loop, with latency figures.
pub fn bench(config: Config, names: &[String], json: bool) -> Result<(), CliError> {
    let scenarios = select_scenarios(&config, names)?;
    let plant = Plant::new(config.model());
    let mut controller =
        Controller::new(config.clone()).map_err(|e| CliError::Runtime(e.to_string()))?;
    let mut reports = Vec::new();
    for scenario in &scenarios {
        if !json {
            eprintln!("running {} …", scenario.name);
        }
        let out = run(
            &mut controller,
            &plant,
            scenario,
            RunLimits::default(),
            |_, _| {},
        )
        .map_err(|e| CliError::Runtime(e.to_string()))?;
        reports.push(report_of(&out));
    }
    let mut cold: Vec<f64> = reports.iter().map(|r| r.cold_solve_ms).collect();
    cold.sort_by(f64::total_cmp);
    let report = BenchReport {
        cold_solve_ms: percentile(&cold, 50.0),
        scenarios: reports,
        horizon: config.mpc.horizon,
        hessian: config.mpc.hessian,
    };
    if json {
        return print_json(&report);
    }
    println!(
        "horizon {}, hessian {:?}; warm-started solve times in ms",
        report.horizon, report.hessian
    );
    println!(
        "{:28} {:>7} {:>8} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>5} {:>5}",
        "scenario",
        "reached",
        "error_m",
        "time_s",
        "steps",
        "p50",
        "p90",
        "p99",
        "max",
        "it_p50",
        "it_mx",
        "miss"
    );
    for r in &report.scenarios {
        println!(
            "{:28} {:>7} {:>8.3} {:>7.1} {:>6} {:>6.2} {:>6.2} {:>6.2} {:>6.2} {:>6} {:>5} {:>5}",
            r.name,
            r.reached,
            r.final_error_m,
            r.sim_time_s,
            r.solves,
            r.solve_ms.p50,
            r.solve_ms.p90,
            r.solve_ms.p99,
            r.solve_ms.max,
            r.iterations.p50,
            r.iterations.max,
            r.deadline_misses
        );
    }
    println!(
        "cold first step (median over scenarios): {:.2} ms",
        report.cold_solve_ms
    );
    Ok(())
}

/// `demo`: one closed-loop scenario, with progress and the outcome.
pub fn demo(config: Config, scenario: &str) -> Result<bool, CliError> {
    let scenario = select_scenarios(&config, &[scenario.to_string()])?.remove(0);
    let plant = Plant::new(config.model());
    let mut controller =
        Controller::new(config.clone()).map_err(|e| CliError::Runtime(e.to_string()))?;
    println!(
        "demo `{}`: push the {:.3} x {:.3} m box to ({:.2}, {:.2}); MPC N = {}, dt = {} s",
        scenario.name,
        config.object.depth,
        config.object.width,
        scenario.goal[0],
        scenario.goal[1],
        config.mpc.horizon,
        config.mpc.dt
    );
    let limits = RunLimits::default();
    let steps_per_report = (1.0 / config.mpc.dt).round().max(1.0) as usize;
    let out = run(&mut controller, &plant, &scenario, limits, |r, error| {
        let k = (r.time / config.mpc.dt).round() as usize;
        if k.is_multiple_of(steps_per_report) {
            println!(
                "t = {:5.1} s  object ({:6.3}, {:6.3})  to goal {:.3} m  v {:.3} m/s  ω {:+.3} rad/s  f_n {:5.2} N  {} in {:.1} ms",
                r.time,
                r.object[0],
                r.object[1],
                error,
                r.output.command.v,
                r.output.command.omega,
                r.push_force(),
                status_name(r.output.status),
                ms(r.output.solve_time)
            );
        }
    })
    .map_err(|e| CliError::Runtime(e.to_string()))?;
    let report = report_of(&out);
    println!(
        "{}: final error {:.3} m after {:.1} s simulated; {} steps, warm solve p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; {} deadline misses",
        if out.reached { "REACHED" } else { "NOT REACHED" },
        out.final_error,
        out.sim_time,
        report.solves,
        report.solve_ms.p50,
        report.solve_ms.p99,
        report.solve_ms.max,
        report.deadline_misses
    );
    Ok(out.reached)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&v, 100.0), 100.0);
        assert_eq!(percentile(&[3.0], 90.0), 3.0);
        assert!(percentile(&[], 50.0).is_nan());
    }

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
}
