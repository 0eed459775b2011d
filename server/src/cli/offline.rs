//! `config`, `simulate` and `plan`: one JSON request on stdin, one answer
//! on stdout.

use freepush_model::{Control, State};
use freepush_proto::names::ShortName;
use freepush_proto::v1 as pb;
use serde::{Deserialize, Serialize};

use super::{check_finite, print_json, print_text, read_stdin, read_stdin_json, resolve, CliError};
use crate::controller::{Controller, StepOutput};
use crate::Config;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::parse_json;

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
