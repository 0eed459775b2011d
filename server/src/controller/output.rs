//! What a control step answers: the command, where it came from, and the
//! plan and solver figures behind it.

use std::time::Duration;

use freepush_config::PathStatus;
use freepush_ipopt::Status;
use freepush_model::{Control, State};

/// A velocity command for the robot.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Command {
    pub v: f64,
    pub omega: f64,
}

/// Where the command came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandSource {
    /// The first step of this solve's plan.
    Plan,
    /// This solve failed or missed its deadline; the previous plan's next
    /// step is replayed.
    PreviousPlan,
    /// No usable plan: stop.
    Stop,
}

/// Why a pose goal was given up after a miss
/// ([`freepush_config::OnMiss`]); the robot stops where the box is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Miss {
    /// A miss, and the session's `on_miss` is `stop`.
    Stopped,
    /// A miss whose new route would have taken the goal's new routes
    /// beyond the session's `max_reroute_travel`.
    TravelLimit,
    /// A miss after the goal's last new route
    /// ([`super::tuning::RouteTuning::max_reroutes`]).
    ReroutesExhausted,
}

impl Miss {
    /// The snake-case name (`travel_limit`), as in the bench's JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Miss::Stopped => "stopped",
            Miss::TravelLimit => "travel_limit",
            Miss::ReroutesExhausted => "reroutes_exhausted",
        }
    }
}

/// A measured state component that was outside the OCP's bounds and was
/// moved onto them before planning.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Adjustment {
    pub field: &'static str,
    pub measured: f64,
    pub used: f64,
}

/// The planned trajectory: `states[0]` is the (adjusted) measured state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Plan {
    pub states: Vec<State>,
    pub controls: Vec<Control>,
    /// Robot pose `[x, y, θ]` at each state.
    pub robot: Vec<[f64; 3]>,
    /// Object pose `[x, y, θ]` at each state.
    pub object: Vec<[f64; 3]>,
    /// Push force f_n at the start of each interval, N.
    pub push_force: Vec<f64>,
}

/// The outcome of one control step.
#[derive(Debug, Clone)]
pub struct StepOutput {
    pub command: Command,
    pub source: CommandSource,
    /// Status of the solve whose plan is reported (the best of a restart).
    pub status: Status,
    /// Ipopt iterations summed over all solves of this step.
    pub iterations: u32,
    /// Number of Ipopt solves this step made (more than one on a restart).
    pub solves: u32,
    /// Whether this step solved from rolled-out guesses instead of (only)
    /// the warm start: the first step, a moved goal, or no usable plan.
    pub restarted: bool,
    /// Whether the observed box came no closer to the goal over the last
    /// second although it is short of it.
    pub stalled: bool,
    /// Whether this step gave its pose goal a new route because the box had
    /// stalled under the terminal cost (at most twice a goal).
    pub rerouted: bool,
    /// Pose goals: the new routes given to the goal so far, and their
    /// length in all, m (0 and 0 for paths).
    pub reroutes: u32,
    pub reroute_travel: f64,
    /// The goal was given up: why. The command is a stop, made without a
    /// solve (`solves` 0; `status` then means nothing).
    pub miss: Option<Miss>,
    /// Whether this step had no warm start and began from a template of an
    /// earlier cold start ([`crate::template`]) instead of a rollout.
    pub templated: bool,
    /// Wall-clock time spent in the solver.
    pub solve_time: Duration,
    /// Whether the deadline cut this step's solves before any produced a
    /// plan, so the command is a fallback.
    pub deadline_missed: bool,
    /// Objective value of the reported plan.
    pub cost: f64,
    /// The plan the command came from (empty when stopping).
    pub plan: Plan,
    pub adjustments: Vec<Adjustment>,
    /// Path steps: where the planned-from box is on the path.
    pub path: Option<PathStatus>,
    /// The actuation delay the plan was made for, control periods (the
    /// online estimate with `mpc.estimate_delay`).
    pub delay_periods: usize,
    /// With online friction adaptation on: the floor friction μ_g this
    /// step planned with (the estimate after observing its state).
    pub friction_mu: Option<f64>,
}

impl StepOutput {
    /// A step that has no plan yet: a stop, with the solver's figures and
    /// the observation's to be filled in.
    pub(super) fn stop(status: Status) -> Self {
        Self {
            command: Command::default(),
            source: CommandSource::Stop,
            status,
            iterations: 0,
            solves: 0,
            restarted: false,
            stalled: false,
            rerouted: false,
            reroutes: 0,
            reroute_travel: 0.0,
            miss: None,
            templated: false,
            solve_time: Duration::ZERO,
            deadline_missed: false,
            cost: f64::NAN,
            plan: Plan::default(),
            adjustments: Vec::new(),
            path: None,
            delay_periods: 0,
            friction_mu: None,
        }
    }
}
