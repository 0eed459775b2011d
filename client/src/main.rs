//! `freepush`: the command line of the freepush MPC service.
//!
//! - `demo`: a closed-loop push of the embedded plant through the service
//!   (starts a local `freepush-server` when no `--server` is given);
//! - `plan`, `simulate`, `stats`: the one-shot RPCs, JSON out;
//! - `health`: exit 0 iff the server reports SERVING (container HEALTHCHECK);
//! - `load`: M real-time robots against a local server, latency summary;
//! - `config`: the effective configuration of a partial one, offline.
//!
//! Every command that talks to a server takes the connection flags:
//! `--tls-ca`, `--tls-cert`/`--tls-key` (mutual TLS), `--tls-domain`,
//! `--token`/`--token-file`, each also a `FREEPUSH_CLIENT_*` variable.
//!
//! Exit codes: 0 success, 1 failure (goal not reached, not serving, RPC
//! error), 2 bad flags or input, 130 interrupted.

use std::io::Read;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use freepush_client::closed_loop::{self, LoopOptions};
use freepush_client::config::{self, SessionConfigBuilder};
use freepush_client::local_server::{locate_server, LocalServer, LocalServerOptions};
use freepush_client::{
    connect, json, load, pb, ConnectOptions, Error, ServingStatus, TlsOptions, Token,
};
use freepush_plant::{relative_goal, PlantKind, PlantSettings};
use freepush_proto::latency::brief;
use serde::Deserialize;

#[derive(Parser)]
#[command(
    name = "freepush",
    version,
    about = "Client of the freepush real-time pushing MPC service"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone, Debug)]
struct Conn {
    /// Connect timeout per attempt, s.
    #[arg(long, default_value_t = 5.0, value_parser = positive_f64)]
    connect_timeout_s: f64,
    /// Connection retries after the first attempt.
    #[arg(long)]
    retries: Option<u32>,
    /// TLS: trust the server's certificate if this CA (PEM) signed it
    /// (makes an address without a scheme https://). An https:// address
    /// without it trusts the system's roots.
    #[arg(long, env = "FREEPUSH_CLIENT_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Mutual TLS: this client's certificate (PEM); needs --tls-key.
    #[arg(long, env = "FREEPUSH_CLIENT_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The key of --tls-cert (PEM).
    #[arg(long, env = "FREEPUSH_CLIENT_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// The name the server's certificate must carry, when it is not the
    /// address's host.
    #[arg(long, env = "FREEPUSH_CLIENT_TLS_DOMAIN")]
    tls_domain: Option<String>,
    /// Bearer token for a server with --auth-token-file (prefer the
    /// environment variable or --token-file: a flag shows in `ps`).
    #[arg(
        long,
        env = "FREEPUSH_CLIENT_TOKEN",
        hide_env_values = true,
        conflicts_with = "token_file"
    )]
    token: Option<String>,
    /// File whose first line is the bearer token.
    #[arg(long, env = "FREEPUSH_CLIENT_TOKEN_FILE")]
    token_file: Option<PathBuf>,
}

impl Conn {
    fn options(&self, default_retries: u32) -> Result<ConnectOptions, Failure> {
        let tls = if self.tls_ca.is_some() || self.tls_cert.is_some() || self.tls_domain.is_some() {
            let mut tls = TlsOptions::from_files(
                self.tls_ca.as_deref(),
                self.tls_cert.as_deref(),
                self.tls_key.as_deref(),
            )?;
            tls.domain = self.tls_domain.clone();
            Some(tls)
        } else {
            None
        };
        let token = match (&self.token, &self.token_file) {
            (Some(t), _) => Some(Token::new(t)?),
            (None, Some(path)) => Some(Token::from_file(path)?),
            (None, None) => None,
        };
        Ok(ConnectOptions {
            timeout: Duration::from_secs_f64(self.connect_timeout_s),
            retries: self.retries.unwrap_or(default_retries),
            tls,
            token,
            ..Default::default()
        })
    }
}

#[derive(Args, Clone, Debug)]
struct Goal {
    /// Goal distance from the box's start, m.
    #[arg(long, default_value_t = 1.5, value_parser = positive_f64)]
    goal_distance: f64,
    /// Goal bearing from the box's heading, degrees (positive to the left).
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true, value_parser = finite_f64)]
    goal_bearing_deg: f64,
}

#[derive(Subcommand)]
enum Command {
    /// Push the box to a goal in closed loop through the service.
    Demo {
        /// Server address; when absent a local freepush-server is started.
        #[arg(long, env = "FREEPUSH_SERVER")]
        server: Option<String>,
        #[command(flatten)]
        goal: Goal,
        /// Follow a path instead of pushing to a goal: `s-curve` (two
        /// opposite 1 m arcs, 3 m), `quarter-circle` (radius 1.5 m), both
        /// from the box's start, or a JSON file
        /// {"points": [[x, y], ...], "speed": m/s} in the world frame (the
        /// box starts at its centre, the robot at the origin facing +x).
        #[arg(long)]
        path: Option<String>,
        /// Desired box speed along the path, m/s [default: the path file's,
        /// else the server's default].
        #[arg(long, value_parser = positive_f64)]
        path_speed: Option<f64>,
        /// Write an SVG picture of the push (trajectories, commands) here.
        #[arg(long, default_value = "freepush-demo.svg")]
        svg: PathBuf,
        /// Do not write the SVG picture.
        #[arg(long)]
        no_svg: bool,
        /// Simulated time limit, s.
        #[arg(long, default_value_t = 40.0, value_parser = positive_f64)]
        time_limit: f64,
        /// Object distance to the goal that counts as reached, m
        /// [default: the session's goal_tolerance].
        #[arg(long, value_parser = positive_f64)]
        tolerance: Option<f64>,
        /// Pace the loop at the control rate (wall clock) instead of lock-step.
        #[arg(long)]
        realtime: bool,
        /// physics (rapier3d, Coulomb floor friction) or model (the
        /// controller's own model, the optimistic case).
        #[arg(long, default_value = "physics")]
        plant: PlantKind,
        /// Pose noise, no twist, one period of delay and a box ±20 % off
        /// in mass and friction (the bench's realistic rows).
        #[arg(long)]
        realistic: bool,
        /// Seed of the realistic box's draw and pose noise (with
        /// `--realistic`): other seeds check that an outcome is not one
        /// draw's luck.
        #[arg(long, default_value_t = 0, requires = "realistic")]
        seed: u64,
        /// Configuration file (JSON: {"robot", "object", "mpc"}).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Only the outcome and the latency summary, no per-second progress.
        #[arg(long)]
        quiet: bool,
        /// Show the local server's log on stderr.
        #[arg(long)]
        server_log: bool,
        #[command(flatten)]
        conn: Conn,
    },
    /// One cold-started solve from rest; prints the reply as JSON.
    Plan {
        #[arg(long, env = "FREEPUSH_SERVER", default_value = freepush_client::DEFAULT_ADDRESS)]
        server: String,
        #[command(flatten)]
        goal: Goal,
        /// Configuration file (JSON).
        #[arg(long)]
        config: Option<PathBuf>,
        #[command(flatten)]
        conn: Conn,
    },
    /// Roll the model forward: JSON {"config", "x0", "u", "dt"} on stdin, {"x"} on stdout.
    Simulate {
        #[arg(long, env = "FREEPUSH_SERVER", default_value = freepush_client::DEFAULT_ADDRESS)]
        server: String,
        #[command(flatten)]
        conn: Conn,
    },
    /// Print the server's statistics as JSON.
    Stats {
        #[arg(long, env = "FREEPUSH_SERVER", default_value = freepush_client::DEFAULT_ADDRESS)]
        server: String,
        #[command(flatten)]
        conn: Conn,
    },
    /// Exit 0 iff the server's health check says SERVING.
    Health {
        #[arg(long, env = "FREEPUSH_SERVER", default_value = freepush_client::DEFAULT_ADDRESS)]
        server: String,
        /// Service to check ("" is the whole server).
        #[arg(long, default_value = "")]
        service: String,
        #[command(flatten)]
        conn: Conn,
    },
    /// Print the effective configuration: a partial configuration JSON on
    /// stdin, the complete one with every default filled in on stdout (no
    /// server needed; the same output as `freepush-server config`).
    Config,
    /// Real-time load: M robots, each its own stream and plant (loopback only).
    Load {
        /// Server address, or several separated by commas: a robot refused
        /// by one (RESOURCE_EXHAUSTED) or that cannot reach it goes on to the next.
        #[arg(long, env = "FREEPUSH_SERVER", default_value = freepush_client::DEFAULT_ADDRESS)]
        server: String,
        /// Concurrent robots.
        #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=1000))]
        sessions: u32,
        /// Observations per second per robot.
        #[arg(long, default_value_t = 10.0, value_parser = positive_f64)]
        rate: f64,
        /// Length of the run, s (at most 3600).
        #[arg(long, default_value_t = 60.0, value_parser = duration_s)]
        duration: f64,
        /// Distance of each robot's goals, m.
        #[arg(long, default_value_t = 1.5, value_parser = positive_f64)]
        goal_distance: f64,
        /// physics or model: the world each robot pushes in.
        #[arg(long, default_value = "model")]
        plant: PlantKind,
        /// Spread the robots' session starts evenly over this many seconds
        /// (0: all start at once, the worst case for cold first solves).
        #[arg(long, default_value_t = 0.0, value_parser = finite_non_negative)]
        ramp_up_s: f64,
        /// Configuration file (JSON).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        conn: Conn,
    },
}

fn finite_non_negative(s: &str) -> Result<f64, String> {
    match finite_f64(s)? {
        v if v >= 0.0 => Ok(v),
        v => Err(format!("must be >= 0, got {v}")),
    }
}

fn finite_f64(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err("must be finite".into())
    }
}

fn positive_f64(s: &str) -> Result<f64, String> {
    let v = finite_f64(s)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err("must be > 0".into())
    }
}

fn duration_s(s: &str) -> Result<f64, String> {
    let v = positive_f64(s)?;
    if v <= 3600.0 {
        Ok(v)
    } else {
        Err("must be at most 3600".into())
    }
}

/// Why a command failed, with its exit code.
enum Failure {
    /// Bad flags or input: 2.
    Usage(String),
    /// Anything else: 1.
    Runtime(String),
}

impl From<freepush_config::ParamError> for Failure {
    fn from(e: freepush_config::ParamError) -> Self {
        Failure::Usage(format!("config.{e}"))
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        match e {
            Error::Input(m) => Failure::Usage(m),
            Error::InvalidAddress { .. } => Failure::Usage(e.to_string()),
            // The server refused the input: as bad as a bad flag.
            Error::Status {
                code: tonic::Code::InvalidArgument,
                ..
            } => Failure::Usage(e.to_string()),
            other => Failure::Runtime(other.to_string()),
        }
    }
}

fn load_config(path: Option<&PathBuf>) -> Result<pb::Config, Failure> {
    let Some(path) = path else {
        return Ok(pb::Config::default());
    };
    let text = std::fs::read_to_string(path)
        .map_err(|e| Failure::Usage(format!("cannot read {}: {e}", path.display())))?;
    let parsed = config::parse_partial(&text)
        .map_err(|e| Failure::Usage(format!("{}: config.{e}", path.display())))?;
    // Refuse out-of-range values here, naming the field, before any server.
    config::effective(&parsed)
        .map_err(|e| Failure::Usage(format!("{}: config.{e}", path.display())))?;
    Ok(parsed)
}

fn read_stdin() -> Result<String, Failure> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .map_err(|e| Failure::Runtime(format!("reading stdin: {e}")))?;
    Ok(text)
}

fn print_json(value: &serde_json::Value) -> Result<(), Failure> {
    print_text(&value.to_string())
}

fn print_text(text: &str) -> Result<(), Failure> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(Failure::Runtime(format!("writing stdout: {e}")))
        }
        _ => Ok(()),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PathFile {
    points: Vec<[f64; 2]>,
    speed: Option<f64>,
}

/// The path of `demo --path`: a named shape from the box's start pose, or
/// a JSON file.
fn demo_path(
    arg: &str,
    speed: Option<f64>,
    start: [f64; 3],
    config: &freepush_config::Config,
) -> Result<freepush_config::BoxPath, Failure> {
    use freepush_config::path::Shape;
    let (points, file_speed) = match Shape::from_name(arg) {
        Some(shape) => (shape.points(start), None),
        None => {
            let text = std::fs::read_to_string(arg).map_err(|e| {
                Failure::Usage(format!(
                    "--path: `{arg}` is neither s-curve, quarter-circle nor a readable file: {e}"
                ))
            })?;
            let f: PathFile = serde_json::from_str(&text)
                .map_err(|e| Failure::Usage(format!("--path {arg}: {e}")))?;
            (f.points, f.speed)
        }
    };
    let message = config::path(&points, speed.or(file_speed));
    freepush_config::convert::path(&message, config)
        .map_err(|e| Failure::Usage(format!("--path {arg}: {e}")))
}

#[allow(clippy::too_many_arguments)]
async fn demo(
    address: String,
    local: bool,
    goal_args: Goal,
    path_arg: Option<(String, Option<f64>)>,
    svg: Option<PathBuf>,
    time_limit: f64,
    tolerance: Option<f64>,
    realtime: bool,
    plant_settings: PlantSettings,
    config: pb::Config,
    quiet: bool,
    conn: Conn,
) -> Result<bool, Failure> {
    let client = connect(&address, conn.options(3)?).await?;
    let c = config::effective(&config)?;
    let model = c.model();
    let dt = c.mpc.dt;
    let state = [0.0; freepush_model::NX];
    let mut plant = plant_settings
        .build(&c.robot, &c.object, &state, dt)
        .map_err(|e| Failure::Usage(e.to_string()))?;
    let g = relative_goal(
        &model,
        &state,
        goal_args.goal_distance,
        goal_args.goal_bearing_deg,
    );
    let start = plant.object_pose();
    let path = path_arg
        .as_ref()
        .map(|(arg, speed)| demo_path(arg, *speed, start, &c))
        .transpose()?;
    let goal = match &path {
        Some(p) => {
            let end = p.end_goal();
            config::goal(end[0], end[1])
        }
        None => config::goal(g[0], g[1]),
    };
    println!(
        "demo on the {} plant{}: push the {} x {} m box from ({:.3}, {:.3}) to ({:.3}, {:.3}): {} m at {}°; \
         server {}{}",
        plant_settings.kind.as_str(),
        if plant_settings.mismatch.fraction > 0.0 {
            " (realistic sensing, mismatched box)"
        } else {
            ""
        },
        model.object.depth,
        model.object.width,
        start[0],
        start[1],
        goal.x,
        goal.y,
        goal_args.goal_distance,
        goal_args.goal_bearing_deg,
        client.address(),
        if local { " (local)" } else { "" }
    );
    let mut builder = SessionConfigBuilder::new(goal.x, goal.y)
        .config(config.clone())
        .session_name("freepush demo");
    if let Some(p) = &path {
        println!(
            "following the path `{}`: {} waypoints, {:.2} m at {:.2} m/s",
            path_arg.as_ref().map_or("", |(a, _)| a.as_str()),
            p.points().len(),
            p.length(),
            p.speed()
        );
        builder = builder.path(freepush_config::convert::path_to_proto(p));
    }
    if let Some(t) = tolerance {
        builder = builder.goal_tolerance(t);
    }
    let tolerance =
        tolerance.unwrap_or_else(|| freepush_config::SessionSettings::default().goal_tolerance);
    let session_config = builder.build();
    let mut session = client.session(session_config).await?;
    let every = ((1.0 / dt).round() as usize).max(1);
    let mut k = 0usize;
    let options = LoopOptions {
        time_limit,
        tolerance,
        realtime,
        ..Default::default()
    };
    let report = |s: &closed_loop::StepRecord| {
        if !quiet && s.reply.rerouted {
            println!(
                "t = {:5.1} s  the box stalled {:.3} m from the goal under the terminal cost: a new route loops round to it",
                s.time, s.goal_distance
            );
        }
        if !quiet && k.is_multiple_of(every) {
            let lateral = s
                .lateral_error
                .map(|e| {
                    format!(
                        "  path {:.2}/{:.2} m, lateral {:.3} m",
                        s.reply.path_progress,
                        s.reply.path_progress + s.reply.path_remaining,
                        e
                    )
                })
                .unwrap_or_default();
            println!(
                "t = {:5.1} s  object ({:6.3}, {:6.3})  to goal {:.3} m  v {:.3} m/s  ω {:+.3} rad/s  {:<16}  solve {:6.1} ms  rtt {:6.1} ms{lateral}",
                s.time,
                s.truth.object[0],
                s.truth.object[1],
                s.goal_distance,
                s.reply.v,
                s.reply.omega,
                s.status(),
                s.solve_ms(),
                s.round_trip_ms
            );
        }
        k += 1;
    };
    let outcome = match &path {
        Some(p) => closed_loop::run_path(&mut session, plant.as_mut(), p, options, report).await?,
        None => closed_loop::run(&mut session, plant.as_mut(), goal, options, report).await?,
    };
    let _ = session.finish().await;
    println!(
        "{}: final error {:.3} m after {:.1} s simulated ({} steps, {:.2} s wall)",
        if outcome.reached {
            "REACHED"
        } else {
            "NOT REACHED"
        },
        outcome.final_error,
        outcome.sim_time,
        outcome.steps.len(),
        outcome.wall_time
    );
    println!("round trip: {}", brief(&outcome.round_trip()));
    println!("server:     {}", brief(&outcome.server()));
    println!("solve:      {}", brief(&outcome.solve()));
    println!(
        "deadline misses {} of {}, dropped observations {}, reconnects {}, new routes {}",
        outcome.deadline_misses(),
        outcome.steps.len(),
        outcome.dropped(),
        outcome.reconnects,
        outcome.steps.iter().filter(|s| s.reply.rerouted).count()
    );
    // The delay the last solved step planned for (stops carry none).
    if let Some(r) = outcome
        .steps
        .iter()
        .rev()
        .map(|s| &s.reply)
        .find(|r| r.source != pb::CommandSource::Stop as i32)
    {
        println!(
            "actuation delay planned for: {} period(s) (mpc.delay_periods, estimated online unless mpc.estimate_delay is false)",
            r.delay_periods
        );
    }
    let lateral = outcome.lateral_error();
    if let Some((rmse, max)) = lateral {
        println!("lateral error to the path: RMSE {rmse:.3} m, max {max:.3} m");
    }
    if let Some(svg_path) = svg {
        let what = match (&path_arg, lateral) {
            (Some((arg, _)), Some((rmse, max))) => {
                format!("path {arg} (lateral RMSE {rmse:.3} m, max {max:.3} m)")
            }
            _ => format!(
                "{} m at {}°",
                goal_args.goal_distance, goal_args.goal_bearing_deg
            ),
        };
        let title = format!(
            "freepush demo: {what}, {} in {:.1} s (error {:.3} m)",
            if outcome.reached {
                "reached"
            } else {
                "not reached"
            },
            outcome.sim_time,
            outcome.final_error
        );
        let text = freepush_client::svg::render(&outcome, &model, tolerance, &title);
        std::fs::write(&svg_path, text)
            .map_err(|e| Failure::Runtime(format!("writing {}: {e}", svg_path.display())))?;
        println!("wrote {}", svg_path.display());
    }
    Ok(outcome.reached)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SimulateInput {
    #[serde(default)]
    config: Option<pb::Config>,
    x0: Vec<f64>,
    u: Vec<[f64; 2]>,
    dt: Option<f64>,
}

async fn simulate(server: String, conn: Conn) -> Result<bool, Failure> {
    let text = read_stdin()?;
    let input: SimulateInput =
        serde_json::from_str(&text).map_err(|e| Failure::Usage(format!("invalid input: {e}")))?;
    let config = input.config.unwrap_or_default();
    let dt = input.dt.unwrap_or(
        config::effective(&config)
            .map_err(|e| Failure::Usage(format!("config.{e}")))?
            .mpc
            .dt,
    );
    let client = connect(&server, conn.options(3)?).await?;
    let reply = client
        .simulate(pb::SimulateRequest {
            config: Some(config),
            x0: Some(pb::State { values: input.x0 }),
            controls: input
                .u
                .iter()
                .map(|u| pb::ControlInput { a: u[0], xi: u[1] })
                .collect(),
            dt,
        })
        .await?;
    let x: Vec<&Vec<f64>> = reply.states.iter().map(|s| &s.values).collect();
    print_json(&serde_json::json!({ "x": x }))?;
    Ok(true)
}

async fn run(command: Command, local: Option<String>) -> Result<bool, Failure> {
    match command {
        Command::Demo {
            server,
            goal,
            path,
            path_speed,
            svg,
            no_svg,
            time_limit,
            tolerance,
            realtime,
            plant,
            realistic,
            seed,
            config,
            quiet,
            server_log: _,
            conn,
        } => {
            let svg = (!no_svg).then_some(svg);
            let config = load_config(config.as_ref())?;
            let is_local = local.is_some();
            let address = local.or(server).expect("a server address");
            let plant_settings = if realistic {
                PlantSettings::realistic(plant, seed)
            } else {
                PlantSettings::nominal(plant)
            };
            demo(
                address,
                is_local,
                goal,
                path.map(|p| (p, path_speed)),
                svg,
                time_limit,
                tolerance,
                realtime,
                plant_settings,
                config,
                quiet,
                conn,
            )
            .await
        }
        Command::Config => {
            let text = read_stdin()?;
            let text = if text.trim().is_empty() { "{}" } else { &text };
            let c = freepush_config::Config::from_json(text)
                .map_err(|e| Failure::Usage(e.to_string()))?;
            print_text(&c.to_json_pretty())?;
            Ok(true)
        }
        Command::Plan {
            server,
            goal,
            config,
            conn,
        } => {
            let config = load_config(config.as_ref())?;
            let model = config::effective(&config)?.model();
            let state = [0.0; freepush_model::NX];
            let g = relative_goal(&model, &state, goal.goal_distance, goal.goal_bearing_deg);
            let g = pb::Goal {
                x: g[0],
                y: g[1],
                theta: g[2],
            };
            let client = connect(&server, conn.options(3)?).await?;
            let reply = client.plan_from(config, &state, g).await?;
            print_json(&json::plan_reply(&reply))?;
            Ok(true)
        }
        Command::Simulate { server, conn } => simulate(server, conn).await,
        Command::Stats { server, conn } => {
            let client = connect(&server, conn.options(3)?).await?;
            print_json(&json::stats_reply(&client.stats().await?))?;
            Ok(true)
        }
        Command::Health {
            server,
            service,
            conn,
        } => {
            let client = connect(&server, conn.options(0)?).await?;
            let status = tokio::time::timeout(
                Duration::from_secs_f64(conn.connect_timeout_s),
                client.health(&service),
            )
            .await
            .map_err(|_| Failure::Runtime("health check timed out".into()))??;
            println!("{}", status.as_str_name());
            Ok(status == ServingStatus::Serving)
        }
        Command::Load {
            server,
            sessions,
            rate,
            duration,
            goal_distance,
            plant,
            ramp_up_s,
            config,
            json,
            conn,
        } => {
            // Several servers: comma-separated (robots refused by one go on
            // to the next).
            let mut clients = Vec::new();
            for one in server.split(',') {
                let address = freepush_client::normalize_address(one.trim())?;
                if !load::is_loopback(&address) {
                    return Err(Failure::Usage(format!(
                        "load runs against a loopback server only, not {address}"
                    )));
                }
                // One that cannot be reached is left out: its robots are
                // placed on the others.
                match connect(&address, conn.options(3)?).await {
                    Ok(c) => clients.push(c),
                    Err(e) if server.contains(',') => eprintln!("load: leaving out {address}: {e}"),
                    Err(e) => return Err(e.into()),
                }
            }
            let Some(client) = clients.first() else {
                return Err(Failure::Runtime(format!(
                    "load: no server of {server} could be reached"
                )));
            };
            let config = load_config(config.as_ref())?;
            let report = load::run(
                &clients,
                load::LoadOptions {
                    sessions: sessions as usize,
                    rate_hz: rate,
                    duration: Duration::from_secs_f64(duration),
                    goal_distance,
                    ramp_up: Duration::from_secs_f64(ramp_up_s),
                    config,
                    plant,
                },
            )
            .await;
            if json {
                let value =
                    serde_json::to_value(&report).map_err(|e| Failure::Runtime(e.to_string()))?;
                print_json(&value)?;
            } else {
                println!(
                    "load: {} sessions at {} Hz for {:.1} s against {}",
                    report.sessions,
                    report.rate_hz,
                    report.duration_s,
                    client.address()
                );
                println!(
                    "admitted {} of {}, refused {} (RESOURCE_EXHAUSTED)",
                    report.admitted, report.sessions, report.refused
                );
                if clients.len() > 1 {
                    println!("admitted per server: {:?}", report.admitted_per_server);
                }
                for m in &report.refusal_messages {
                    println!("refused: {m}");
                }
                println!(
                    "observations {}, replies {} (unanswered {}), goals reached {}",
                    report.observations, report.replies, report.unanswered, report.goals_reached
                );
                println!("round trip: {}", brief(&report.round_trip_ms));
                println!("server:     {}", brief(&report.server_ms));
                println!("solve:      {}", brief(&report.solve_ms));
                println!(
                    "deadline misses {} ({:.2} % of replies), on time {:.2} %, dropped observations {}, errors {}",
                    report.deadline_misses,
                    100.0 * report.miss_share,
                    100.0 * report.on_time_share,
                    report.dropped_observations,
                    report.errors
                );
                println!(
                    "goal change to first on-time plan: {}",
                    brief(&report.goal_change_to_plan_ms)
                );
                let worst = report.robots.iter().max_by_key(|r| r.deadline_misses);
                if let Some(w) = worst.filter(|w| w.deadline_misses > 0) {
                    println!(
                        "most misses: robot {} with {} of {} replies",
                        w.robot, w.deadline_misses, w.replies
                    );
                }
                for m in &report.error_messages {
                    println!("error: {m}");
                }
            }
            Ok(report.errors == 0)
        }
    }
}

/// Parses the flags; a bad flag is one line on stderr and exit code 2.
fn parse() -> Result<Cli, ExitCode> {
    use clap::error::ErrorKind;
    match Cli::try_parse() {
        Ok(cli) => Ok(cli),
        Err(e) => match e.kind() {
            ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
                let _ = e.print();
                Err(ExitCode::SUCCESS)
            }
            ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
                let _ = e.print();
                Err(ExitCode::from(2))
            }
            _ => {
                let rendered = e.render().to_string();
                let mut lines = rendered.lines().skip_while(|l| l.trim().is_empty());
                let mut first = lines
                    .next()
                    .unwrap_or("invalid arguments")
                    .trim()
                    .trim_start_matches("error: ")
                    .to_string();
                // clap lists what a message refers to on the indented
                // lines after it ("not provided:\n  --realistic").
                if first.ends_with(':') {
                    let items: Vec<&str> = lines
                        .take_while(|l| l.starts_with(' ') && !l.trim().is_empty())
                        .map(str::trim)
                        .collect();
                    first = format!("{first} {}", items.join(", "));
                }
                eprintln!("error: {first} (see `freepush --help`)");
                Err(ExitCode::from(2))
            }
        },
    }
}

fn main() -> ExitCode {
    let cli = match parse() {
        Ok(cli) => cli,
        Err(code) => return code,
    };

    // `demo` without --server: start a local server first, on the main
    // thread (it lives as long as the server should; see local_server).
    let mut local_server = None;
    if let Command::Demo {
        server: None,
        server_log,
        ..
    } = &cli.command
    {
        let started = locate_server().and_then(|bin| {
            let mut options = LocalServerOptions::new(bin);
            options.inherit_stderr = *server_log;
            LocalServer::start(options)
        });
        match started {
            Ok(s) => local_server = Some(s),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(1);
            }
        }
    }
    let local_address = local_server.as_ref().map(|s| s.address().to_string());

    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let result = runtime.block_on(async {
        tokio::select! {
            r = run(cli.command, local_address) => Some(r),
            _ = shutdown_signal() => None,
        }
    });
    drop(runtime);
    // Stops the local server (SIGTERM, then SIGKILL after the grace period).
    if let Some(mut server) = local_server.take() {
        let _ = server.stop();
    }
    match result {
        None => {
            eprintln!("interrupted");
            ExitCode::from(130)
        }
        Some(Ok(true)) => ExitCode::SUCCESS,
        Some(Ok(false)) => ExitCode::from(1),
        Some(Err(Failure::Usage(m))) => {
            eprintln!("error: {m}");
            ExitCode::from(2)
        }
        Some(Err(Failure::Runtime(m))) => {
            eprintln!("error: {m}");
            ExitCode::from(1)
        }
    }
}

/// Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}
