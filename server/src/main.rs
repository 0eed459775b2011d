//! `freepush-server`: the gRPC MPC service (`serve`, the default) and the
//! offline commands `config`, `simulate`, `plan`, `bench` and `demo`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use freepush_model::params::{check_range, ParamError};
use freepush_plant::PlantKind;
use freepush_server::cli::{self, CliError};

#[derive(Parser)]
#[command(
    name = "freepush-server",
    version,
    about = "Real-time MPC for free pushing with a differential-drive robot"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the gRPC API (the default when no subcommand is given).
    Serve(freepush_server::service::ServeArgs),
    /// Print the effective configuration: a partial configuration JSON on
    /// stdin, the complete one with every default filled in on stdout.
    Config,
    /// Roll the model forward: JSON {"config", "x0", "u", "dt"} on stdin, {"x"} on stdout.
    Simulate,
    /// One cold-started MPC solve: JSON {"config", "state", "goal"} on stdin.
    Plan,
    /// Run the closed-loop reference scenarios and report latency.
    Bench {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Configuration file (JSON, same schema as the `config` field).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Run only these scenarios (repeatable).
        #[arg(long = "scenario")]
        scenarios: Vec<String>,
        /// Plants to run on (repeatable): physics (rapier3d, Coulomb floor)
        /// or model (the controller's own model) [default: both].
        #[arg(long = "plant")]
        plants: Vec<PlantKind>,
        /// Only the realistic rows (pose noise, no twist, one period of
        /// delay, mass and μ ±20 %), or only the nominal ones.
        #[arg(long, value_parser = ["nominal", "realistic"])]
        rows: Option<String>,
        /// Pushing modes to run each scenario in (repeatable): free (the
        /// paper's free pushing) or stable (the stable-pushing baseline,
        /// `mpc.mode = "stable"`) [default: the configuration's, free].
        #[arg(long = "mode", value_parser = ["free", "stable"])]
        modes: Vec<String>,
        /// Distance of the box from the goal that counts as reached, m
        /// (a session's `goal_tolerance`).
        #[arg(long, default_value_t = freepush_server::config::SessionSettings::default().goal_tolerance)]
        goal_tolerance: f64,
        /// What a pose goal's miss does (a session's `on_miss`): reroute or
        /// stop [default: reroute].
        #[arg(long, value_parser = ["reroute", "stop"])]
        on_miss: Option<String>,
        /// The length of the new routes one goal may be given, m (a
        /// session's `max_reroute_travel`).
        #[arg(long, default_value_t = freepush_server::config::SessionSettings::default().max_reroute_travel)]
        max_reroute_travel: f64,
        /// Simulated time after which a scenario counts as not reached, s.
        #[arg(long, default_value_t = freepush_server::sim::RunLimits::default().time_limit)]
        time_limit: f64,
        /// Start every cold step from a rollout, never from a template
        /// (seeded, or of an earlier scenario's cold start).
        #[arg(long)]
        no_templates: bool,
        /// Do not seed the templates before the scenarios with converged
        /// first steps towards a grid of goals (as a server does for its
        /// default configuration at start-up), so that only earlier
        /// scenarios' cold starts make templates.
        #[arg(long)]
        no_seed_templates: bool,
        /// First seed of the realistic rows' draws (the box's mass and μ,
        /// the pose noise): scenario number i uses seed + i. Other seeds
        /// check that a result is not one draw's luck.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Draws of the realistic rows: draw d starts at seed + 100 d
        /// (`--draws 7`: seeds 0, 100, …, 600), each on a controller of its
        /// own; the report adds each scenario and row summary over the
        /// draws, median and worst (`over_draws`). Nominal rows run once.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
        draws: u32,
        /// The controller's tuning (JSON, the fields to change of
        /// `ControllerTuning`; not a user setting): to measure a rule by
        /// configuration.
        #[arg(long, hide = true)]
        tuning: Option<PathBuf>,
        /// The physics plant's robot-face friction coefficient (default
        /// that of `plant.physics.contact_mu`, 0.1), to measure how much
        /// the contact friction the controller's model leaves out (or
        /// models with `object.contact_mu`) costs.
        #[arg(long)]
        plant_contact_mu: Option<f64>,
        /// Also write every control step to this file, one JSON object per
        /// line (scenario, time, true box pose, state, command, solver
        /// figures).
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// One closed-loop push in-process, with progress and the outcome.
    Demo {
        /// Scenario name (see `bench`).
        #[arg(long, default_value = "left30_1.5m")]
        scenario: String,
        /// physics (rapier3d, Coulomb floor) or model (the controller's own
        /// model, the optimistic case).
        #[arg(long, default_value = "physics")]
        plant: PlantKind,
        /// Realistic sensing and a mismatched box (as the bench's realistic rows).
        #[arg(long)]
        realistic: bool,
        /// Configuration file (JSON).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Internal: a solver worker process speaking the worker protocol on stdin/stdout.
    #[command(hide = true)]
    Worker,
}

fn run(cli: Cli) -> Result<bool, CliError> {
    match cli.command {
        None => freepush_server::service::serve(freepush_server::service::ServeArgs::from_env())
            .map(|()| true),
        Some(Command::Serve(args)) => freepush_server::service::serve(args).map(|()| true),
        Some(Command::Worker) => freepush_server::service::worker_main().map(|()| true),
        Some(Command::Config) => cli::config().map(|()| true),
        Some(Command::Simulate) => cli::simulate().map(|()| true),
        Some(Command::Plan) => cli::plan().map(|()| true),
        Some(Command::Bench {
            json,
            config,
            scenarios,
            plants,
            rows,
            modes,
            goal_tolerance,
            on_miss,
            max_reroute_travel,
            time_limit,
            no_templates,
            no_seed_templates,
            seed,
            draws,
            tuning,
            plant_contact_mu,
            trace,
        }) => {
            let plants = if plants.is_empty() {
                PlantKind::ALL.to_vec()
            } else {
                plants
            };
            let mut rows = cli::rows(
                &plants,
                rows.map(|r| r == "realistic"),
                seed,
                draws as usize,
            );
            // A session's own ranges, under the flags' names; an hour of
            // simulated time.
            freepush_server::config::SessionSettings {
                goal_tolerance,
                max_reroute_travel,
                ..Default::default()
            }
            .validate()
            .map_err(|e| ParamError::new(format!("--{}", e.field.replace('_', "-")), e.reason))
            .and_then(|()| check_range("--time-limit", time_limit, 0.1, 3600.0))
            .map_err(|e| CliError::Input(e.to_string()))?;
            if let Some(mu) = plant_contact_mu {
                // The physics plant's own check, reported under the flag's name.
                freepush_plant::PhysicsSettings {
                    contact_mu: mu,
                    ..Default::default()
                }
                .validate()
                .map_err(|e| CliError::Input(format!("--plant-contact-mu: {}", e.reason)))?;
                for row in &mut rows {
                    row.contact_mu = Some(mu);
                }
            }
            let modes: Vec<_> = modes
                .iter()
                .map(|m| match m.as_str() {
                    "stable" => freepush_server::config::MpcMode::Stable,
                    _ => freepush_server::config::MpcMode::Free,
                })
                .collect();
            let mut trace = trace
                .map(|path| {
                    std::fs::File::create(&path)
                        .map(std::io::BufWriter::new)
                        .map_err(|e| CliError::Input(format!("--trace {}: {e}", path.display())))
                })
                .transpose()?;
            cli::bench(
                cli::BenchController {
                    config: cli::load_config(config.as_deref())?,
                    tuning: cli::load_tuning(tuning.as_deref())?,
                    templates: cli::TemplateUse {
                        on: !no_templates,
                        seeded: !no_templates && !no_seed_templates,
                    },
                },
                &rows,
                &scenarios,
                &modes,
                freepush_server::sim::RunLimits {
                    tolerance: goal_tolerance,
                    time_limit,
                    miss: freepush_server::controller::MissRule {
                        on_miss: match on_miss.as_deref() {
                            Some("stop") => freepush_server::config::OnMiss::Stop,
                            Some(_) => freepush_server::config::OnMiss::Reroute,
                            None => freepush_server::config::OnMiss::default(),
                        },
                        max_reroute_travel,
                    },
                },
                cli::BenchOutput {
                    json,
                    trace: trace.as_mut().map(|w| w as &mut dyn std::io::Write),
                },
            )
            .and_then(|()| {
                trace.map_or(Ok(()), |mut w| {
                    std::io::Write::flush(&mut w)
                        .map_err(|e| CliError::Runtime(format!("writing the trace: {e}")))
                })
            })
            .map(|()| true)
        }
        Some(Command::Demo {
            scenario,
            config,
            plant,
            realistic,
        }) => cli::demo(
            cli::load_config(config.as_deref())?,
            &cli::Row {
                plant,
                realistic,
                seed: 0,
                contact_mu: None,
                draw: 0,
            },
            &scenario,
        ),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}
