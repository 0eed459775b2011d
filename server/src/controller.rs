//! The MPC controller: one warm-started OCP per robot, answering
//! `step(state, goal)` with the next velocity command and the plan behind
//! it. It owns the Ipopt instance, shifts the previous solution by one
//! interval for the warm start, restarts from several guesses when the
//! robot is parked short of the goal, and falls back to the previous plan
//! when a solve fails.
//!
//! Path goals ([`Controller::set_path`], [`Controller::step_path`]) solve
//! the tracking problem ([`PushProblem::tracking`]): the box's progress is
//! its nearest point on the path ahead of the progress so far, and the
//! reference of interval k is the point `k δt · speed` further along, never
//! behind the box, so a box that lags is pulled on rather than towards a
//! point it has passed, and the stage cost on every interval keeps it from
//! cutting corners; the error along the path weighs less than the error
//! across it, so a box that lags is pulled back onto the path, not along a
//! chord. Past the end of a path that stops there the references run on in
//! its last direction, so the box passes through the end (where the
//! session stops) rather than stalling beside it (measured on the physics
//! plant, BENCHMARKS.md); a path that holds its end puts them on the end
//! with zero weight, so once the horizon reaches past it the problem is the
//! pose goal's terminal cost on the last waypoint.
//!
//! Pose goals are planned along a route by default
//! ([`crate::config::MpcSettings::route_speed`]): the first step for a goal
//! draws an arc and a line from the box to it
//! ([`freepush_config::path::route`]) and every step tracks it as a path,
//! its reference running at the route's speed on the turn and over the
//! approach to the goal and at the cruise speed on the straight between
//! (`SpeedProfile`), so the box arrives in a time set by the route; under
//! the terminal cost alone the plan arrives at the end of its receding
//! horizon and the box creeps in (BENCHMARKS.md section 4). A box that
//! stalls under the terminal cost once its route has ended beside the goal
//! gets a new route from where it stopped, which loops round to the goal
//! (at most twice a goal).
//!
//! With online friction adaptation ([`crate::config::AdaptationSettings`],
//! off by default) every measured state also goes to a
//! [`FrictionEstimator`], and the problem plans with its estimate of μ_g
//! from that step on.

use std::time::{Duration, Instant};

use std::sync::{Arc, Mutex, MutexGuard};

use freepush_config::{BoxPath, PathFinish, PathStatus, PathTracker};
use freepush_ipopt::{
    HessianMode, IterationBudget, OptionValue, Options, Solution, SolveReport, Solver, Start,
    Status,
};
use freepush_model::state::{ix, STATE_NAMES};
use freepush_model::{Control, State, NU, NX};

use crate::adapt::FrictionEstimator;
use crate::config::{Config, HessianStrategy, LinearSolver, MAX_DELAY_PERIODS};
use crate::delay::DelayEstimator;
use crate::ocp::{u_index, x_index, PushProblem, Reference, BLOCK};
use crate::template::{Key, Templates};

/// The robot has "stopped short" when its plan moves the object less than
/// this over the whole horizon while the object is farther than
/// [`STUCK_DISTANCE`] from the goal: then the controller restarts from
/// several guesses.
const STUCK_MOTION: f64 = 0.02;
const STUCK_DISTANCE: f64 = 0.05;
/// Control steps to wait after a restart round that found nothing better,
/// so that a goal the MPC cannot reach does not cost a full deadline on
/// every step.
const RESTART_COOLDOWN: usize = 10;
/// A goal that moves farther than this, m, starts the next step from the
/// rolled-out guesses instead of the warm start: the previous solution
/// and its multipliers belong to the old goal, and from them Ipopt took
/// 3-5 deadline-cut steps (~100 iterations) to converge, against 12-20
/// iterations from a fresh guess (BENCHMARKS.md).
const GOAL_CHANGE: f64 = 0.05;

/// Part of a step's budget kept back from the solver, ms (at most 10 % of
/// it): an iteration can run longer than the solver predicted from the
/// ones before it, and the plan is built after the solve.
const STEP_MARGIN_MS: f64 = 3.0;
/// A restart solve starts only with this much of the budget left: its
/// set-up and first iteration alone take about that (cold, N = 50).
const MIN_RESTART_SOLVE: Duration = Duration::from_millis(4);
/// Bearing of a goal inside a route's turning circle, from the robot's
/// heading, rad, below which a tighter turn ([`TIGHT_TURN`]) plans it
/// instead of a route with a lead-in: 60° goals arrive that way, 90° ones
/// need the lead-in.
const LEAD_IN_BEARING: f64 = 75.0 * std::f64::consts::PI / 180.0;
/// A goal inside a route's turning circle and ahead of the box gets a turn
/// of this fraction of the radius of the arc that ends on it: `left60_1.0m`
/// then arrives on the physics plant in 3.3–3.8 times the straight-line
/// time instead of 8.7–10.1 under the terminal cost (BENCHMARKS.md section
/// 4). On the model plant's soft friction 0.7, 0.8 and 0.9 all swung wide,
/// hence [`TIGHT_ROUTE_OFF`].
const TIGHT_TURN: f64 = 0.8;
/// A tight turn is followed at most at this fraction of the speed at
/// which the robot's turn-rate bound just follows it, and planned with the
/// terminal cost instead when that is below `TIGHT_MIN_SPEED` of the
/// route's speed. `left60_1.0m`'s turn (0.46 m, just followed at 0.23 m/s)
/// thus runs at the default 0.2 m/s, at which it arrives; at a
/// `route_speed` of 0.25 it arrived slowed to 0.2 (ratio 3.57) where
/// unslowed it passed beside its goal and arrived only on a new route
/// (7.98; BENCHMARKS.md section 4).
const TIGHT_SPEED: f64 = 0.87;
const TIGHT_MIN_SPEED: f64 = 0.75;
/// Lateral error, m, at which a box has swung wide of a tight turn and the
/// terminal cost takes over: on the model plant's soft friction the box
/// slides outwards in the turn and would pass 0.1 m beside the goal; on the
/// physics plant it stays closer (0.06 was crossed there too).
const TIGHT_ROUTE_OFF: f64 = 0.09;
/// A path is straight at an arc length where its direction changes by
/// less than `STRAIGHT_TURN` (rad) between `STRAIGHT_SPAN` (m) before and
/// after it; there tracking weighs the contact angle
/// (`mpc.contact_angle_weight`).
const STRAIGHT_SPAN: f64 = 0.1;
const STRAIGHT_TURN: f64 = 0.05;
/// Arc length left on a route, m, below which the box has come to its end.
const ROUTE_END: f64 = 0.01;
/// A route's approach (`mpc.route_approach_length`) slows the box so that
/// its swing across the line dies down before the goal. A box that comes
/// within this much more than the approach of the route's end calm (less
/// than [`CALM_LATERAL`] m off the line and |φ| below [`CALM_PHI`] rad, as
/// measured) needs none, and runs on at the cruise speed until it is no
/// longer calm; from then on the route keeps its approach. The straight
/// push then arrives in 5.3 s instead of 6.1 on both plants' nominal rows;
/// on the physics plant's realistic rows the box is never that calm after
/// a turn or under its pose noise, and no goal moved there by more than
/// 0.2 s (BENCHMARKS.md
/// section 4, "The model plant against the filing").
const CALM_LOOK: f64 = 0.5;
const CALM_LATERAL: f64 = 0.02;
const CALM_PHI: f64 = 4.0 * std::f64::consts::PI / 180.0;
/// A box within [`SLOW_FINISH_LENGTH`] m of its route's end and more than
/// [`SLOW_FINISH_OFFSET`] of the goal tolerance off the line is brought in
/// at [`SLOW_FINISH_SPEED`] m/s at most, so that the finish's weights close
/// the offset before it passes the goal. On a real floor the box swings
/// across its line (the bumper's friction) and, at 0.03 m, passed 8 of 91
/// goals of the physics plant's realistic rows 3–4 cm beside, each then
/// looping round on a new route for about 20 s; slowed this way none did,
/// for 0.1–0.4 s more on other goals (BENCHMARKS.md section 4, "A slower
/// finish for a box off its line").
const SLOW_FINISH_LENGTH: f64 = 0.15;
const SLOW_FINISH_OFFSET: f64 = 0.73;
const SLOW_FINISH_SPEED: f64 = 0.08;

/// Observed progress (issue 8): a step is *stalled* when the observed box
/// has come less than [`STALL_MOTION`] closer to the goal over the last
/// [`STALL_STEPS`] control steps while it is farther than
/// [`STALL_DISTANCE`] from it. This is judged on what is observed, not on
/// the plan: the model's soft friction lets a plan expect the box to coast
/// on when a real floor has stopped it. Reported, and acted on only under
/// the terminal cost of a routed pose goal ([`MAX_REROUTES`]): the two
/// other recoveries measured on the physics plant (a restart round from
/// fresh guesses, and moving the target beyond the goal by the observed
/// offset) did not reach more goals (BENCHMARKS.md section 4).
const STALL_STEPS: usize = 10;
const STALL_MOTION: f64 = 0.005;
const STALL_DISTANCE: f64 = 0.02;
/// How many times one pose goal is given a new route after the box
/// stalled under the terminal cost, typically because it passed beside
/// the goal and ran on: free pushing cannot bring a box back to a goal
/// behind it, so the new route from where it stopped loops round to the
/// goal and approaches it again. Bounded, so that a goal no route reaches
/// does not loop forever.
const MAX_REROUTES: u32 = 2;

/// Budget of each solve of [`Controller::seed_templates`], ms: enough for
/// a cold start to converge (12–15 iterations, about 35 ms).
pub const SEED_DEADLINE_MS: f64 = 500.0;

/// The observed distances to the goal over the last steps.
#[derive(Debug, Default)]
struct Progress {
    history: std::collections::VecDeque<f64>,
    /// What the last [`Progress::observe`] returned.
    stalled: bool,
}

impl Progress {
    fn reset(&mut self) {
        self.history.clear();
        self.stalled = false;
    }

    /// Records the observed distance to the goal; returns whether the box
    /// is stalled short of it.
    fn observe(&mut self, distance: f64) -> bool {
        if distance <= STALL_DISTANCE {
            self.reset();
            return false;
        }
        self.history.push_back(distance);
        if self.history.len() <= STALL_STEPS {
            return false;
        }
        let before = self
            .history
            .pop_front()
            .expect("more than STALL_STEPS entries");
        self.stalled = before - distance < STALL_MOTION;
        self.stalled
    }
}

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
    /// the warm start: the first step, a moved goal, or a parked plan.
    pub restarted: bool,
    /// Whether the observed box came no closer to the goal over the last
    /// second although it is short of it.
    pub stalled: bool,
    /// Whether this step gave its pose goal a new route because the box had
    /// stalled under the terminal cost (at most twice a goal).
    pub rerouted: bool,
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

/// The last accepted plan, replayed when a solve fails.
struct Fallback {
    plan: Plan,
    /// Control steps since it was computed.
    age: usize,
}

pub struct Controller {
    config: Config,
    solver: Solver<PushProblem>,
    /// What the next step warm-starts from: the last accepted solution, or
    /// the best iterate of a step whose solves all failed (typically cut by
    /// the deadline), so solver progress carries over between steps.
    warm_source: Option<Solution>,
    fallback: Option<Fallback>,
    warm: Solution,
    guess: Vec<f64>,
    /// Steps left before restarts are tried again on a parked plan.
    restart_cooldown: usize,
    /// Steps answered by [`Controller::skip`] since the warm source was
    /// stored: the warm start must move that many more intervals.
    skipped: usize,
    /// The goal of the last step.
    goal: Option<[f64; 3]>,
    progress: Progress,
    /// The path of [`Controller::step_path`] and the box's progress on it.
    path: Option<(Arc<BoxPath>, PathTracker)>,
    /// The pose goal of the last route step.
    route_goal: Option<[f64; 3]>,
    /// How the pose goal `route_goal` is planned.
    route: Route,
    /// New routes given to `route_goal` after a stall ([`MAX_REROUTES`]).
    reroutes: u32,
    /// Converged cold starts, the start of later ones towards similar goals;
    /// shared by the controllers of one configuration in a worker.
    templates: Arc<Mutex<Templates>>,
    /// This controller seeds templates ([`Controller::seed_templates`]):
    /// it keeps Ipopt's acceptable cold starts too, where a session's
    /// controller keeps only converged ones.
    seeding: bool,
    /// Online friction adaptation, when on.
    friction: Option<FrictionEstimator>,
    /// The commands of the last [`MAX_DELAY_PERIODS`] steps, oldest first:
    /// the last `delay` of them are still to be applied when the next
    /// observation arrives.
    in_flight: std::collections::VecDeque<Command>,
    /// The online delay estimate, with `mpc.estimate_delay`.
    delay_estimator: Option<DelayEstimator>,
    /// Object distance to the goal that counts as reached, m
    /// ([`Controller::set_goal_tolerance`]).
    goal_tolerance: f64,
}

/// How a pose goal is planned when routes are on
/// ([`crate::config::MpcSettings::route_speed`]).
#[derive(Debug, Clone)]
enum Route {
    /// Not yet decided: the next step draws a route.
    Unplanned,
    /// Along this route, the box at the tracker's progress; `tight` for a
    /// tight turn to a goal inside the turning circle ([`TIGHT_TURN`]).
    Following {
        path: Arc<BoxPath>,
        tracker: PathTracker,
        tight: bool,
        /// The box was not calm near the route's end ([`CALM_LOOK`]): the
        /// route keeps its approach.
        swung: bool,
    },
    /// With the terminal cost alone: the goal was inside the route's
    /// turning circle, ahead of the box and closer than the robot turns at
    /// the route's speed, or the box came to the end of its route beside
    /// the goal. Decided once per goal, so the problem is
    /// not switched back and forth.
    Terminal,
}

/// Errors that make a controller unusable (not solver outcomes, which are
/// data in [`StepOutput`]).
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error("invalid configuration: {0}")]
    Config(#[from] freepush_model::ParamError),
    #[error(transparent)]
    Solver(#[from] freepush_ipopt::Error),
}

fn ipopt_options(config: &Config) -> Options {
    Options {
        tol: config.mpc.tol,
        acceptable_tol: config.mpc.tol * 100.0,
        acceptable_iter: 5,
        max_iter: config.mpc.max_iter,
        hessian: match config.mpc.hessian {
            HessianStrategy::Exact => HessianMode::Exact,
            HessianStrategy::LimitedMemory => HessianMode::LimitedMemory,
        },
        linear_solver: match config.mpc.linear_solver {
            LinearSolver::Mumps => freepush_ipopt::LinearSolver::Mumps,
            LinearSolver::Structured => freepush_ipopt::LinearSolver::Structured,
        },
        // MUMPS redoes its analysis on every re-solve; on this small,
        // well-scaled KKT system, skipping the MC64 permutation/scaling and
        // ordering with plain AMD cut the closed-loop benchmark's CPU time by
        // about a quarter with the same outcomes (BENCHMARKS.md).
        //
        // Ipopt's defaults refine every solution of the KKT system at least
        // once and until its residual ratio is below 1e-10: two back-solves
        // per iteration here. With `tol` 1e-4 a ratio of 1e-8 is ample, and
        // one back-solve per iteration suffices; refinement still runs when
        // a solution is worse (BENCHMARKS.md section 6, "One back-solve per
        // iteration").
        extra: vec![
            ("mumps_permuting_scaling".into(), OptionValue::Int(0)),
            ("mumps_scaling".into(), OptionValue::Int(0)),
            ("mumps_pivot_order".into(), OptionValue::Int(0)),
            ("min_refinement_steps".into(), OptionValue::Int(0)),
            ("residual_ratio_max".into(), OptionValue::Num(1e-8)),
        ],
        ..Options::default()
    }
}

impl Controller {
    pub fn new(config: Config) -> Result<Self, ControllerError> {
        config.validate()?;
        let problem = PushProblem::new(&config);
        let solver = Solver::new(problem, &ipopt_options(&config))?;
        let n = BLOCK * config.mpc.horizon;
        let (config_estimate, prior_delay) = (config.mpc.estimate_delay, config.mpc.delay_periods);
        let friction = config.adaptation.enabled.then(|| {
            FrictionEstimator::new(
                config.adaptation,
                &config.model(),
                config.mpc.dt,
                config.mpc.substeps,
            )
        });
        Ok(Self {
            config,
            solver,
            warm_source: None,
            fallback: None,
            warm: Solution::default(),
            guess: vec![0.0; n],
            restart_cooldown: 0,
            skipped: 0,
            goal: None,
            progress: Progress::default(),
            path: None,
            route_goal: None,
            route: Route::Unplanned,
            reroutes: 0,
            templates: Arc::default(),
            seeding: false,
            friction,
            in_flight: std::collections::VecDeque::new(),
            delay_estimator: config_estimate.then(|| DelayEstimator::new(prior_delay)),
            goal_tolerance: freepush_config::SessionSettings::default().goal_tolerance,
        })
    }

    /// Sets the path that [`Controller::step_path`] follows (progress
    /// starts again); `None` forgets it. The next step starts cold.
    pub fn set_path(&mut self, path: Option<Arc<BoxPath>>) {
        self.reset();
        self.path = path.map(|p| (p, PathTracker::new()));
    }

    pub fn path(&self) -> Option<&Arc<BoxPath>> {
        self.path.as_ref().map(|(p, _)| p)
    }

    /// Makes the solver's problem the pose-goal one or the tracking one
    /// (a new Ipopt instance, and a cold start, when it changes).
    fn use_problem(&mut self, tracking: bool) -> Result<(), ControllerError> {
        if self.solver.problem().is_tracking() != tracking {
            let mut problem = if tracking {
                PushProblem::tracking(&self.config)
            } else {
                PushProblem::new(&self.config)
            };
            if let Some(f) = &self.friction {
                problem.set_friction_mu(f.mu());
            }
            self.solver = Solver::new(problem, &ipopt_options(&self.config))?;
            self.forget_solution();
        }
        Ok(())
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Whether cold starts may begin from templates of earlier ones
    /// ([`crate::template`]; on by default). Off forgets them.
    pub fn use_templates(&mut self, on: bool) {
        self.templates().set_enabled(on);
    }

    /// The templates this controller keeps and uses, to share with others
    /// of the same configuration ([`Controller::share_templates`]).
    pub fn templates_handle(&self) -> Arc<Mutex<Templates>> {
        self.templates.clone()
    }

    /// Keeps and uses `templates` from now on (those of a controller of the
    /// same configuration: a template is a solution of its OCP).
    pub fn share_templates(&mut self, templates: Arc<Mutex<Templates>>) {
        self.templates = templates;
    }

    /// Fills this controller's templates as [`Controller::seed`] does for
    /// its configuration; returns how many templates they then hold.
    pub fn seed_templates(&self) -> Result<usize, ControllerError> {
        Self::seed(&self.config, self.templates.clone())
    }

    /// Fills `templates` with the first steps of `config` from rest towards
    /// the goals of [`crate::template::seed_goals`] (robot at the origin
    /// facing +x, the box ahead of it with d = 0 and φ = 0; each goal's
    /// heading 0), so that a session's first step from rest begins from a
    /// template although no cold start has converged before it: the cold
    /// iteration budget (`mpc.cold_iterations`) cuts most of them short,
    /// and only converged ones are kept. The solves run without that
    /// budget and with [`SEED_DEADLINE_MS`], on a controller of `config`
    /// that shares `templates`; solves that end converged or at Ipopt's
    /// acceptable level (100 × `mpc.tol`) are kept, stuck plans are not.
    /// Returns how many templates `templates` then holds.
    pub fn seed(
        config: &Config,
        templates: Arc<Mutex<Templates>>,
    ) -> Result<usize, ControllerError> {
        let mut config = config.clone();
        config.mpc.deadline_ms = SEED_DEADLINE_MS;
        config.mpc.cold_iterations = 0;
        let mut seeder = Controller::new(config)?;
        seeder.share_templates(templates);
        seeder.seeding = true;
        let start: State = [0.0; freepush_model::NX];
        let object = seeder.solver.problem().model().object_pose(&start);
        for [x, y] in crate::template::seed_goals() {
            seeder.reset();
            seeder.step(&start, [object[0] + x, object[1] + y, 0.0])?;
        }
        let kept = seeder.templates().len();
        Ok(kept)
    }

    fn templates(&self) -> MutexGuard<'_, Templates> {
        lock(&self.templates)
    }

    /// Sets the object distance to the goal that counts as reached, m (the
    /// session's `goal_tolerance`; by default its default): a route's finish
    /// slows a box that would pass farther than that beside the goal
    /// ([`SLOW_FINISH_OFFSET`]).
    pub fn set_goal_tolerance(&mut self, tolerance: f64) -> Result<(), ControllerError> {
        // The session settings' own range.
        freepush_config::SessionSettings {
            goal_tolerance: tolerance,
            ..Default::default()
        }
        .validate()?;
        self.goal_tolerance = tolerance;
        Ok(())
    }

    /// The object distance to the goal that counts as reached, m.
    pub fn goal_tolerance(&self) -> f64 {
        self.goal_tolerance
    }

    /// Changes the per-step wall-clock deadline, ms (must be > 0).
    pub fn set_deadline_ms(&mut self, ms: f64) -> Result<(), ControllerError> {
        freepush_model::params::check_positive("mpc.deadline_ms", ms)?;
        self.config.mpc.deadline_ms = ms;
        Ok(())
    }

    /// Forgets the previous plan, the progress along the path, the
    /// friction estimate (the box may be another), the commands in flight
    /// and the delay estimate (the robot may be another): the next step
    /// starts cold, with the configured friction and delay.
    pub fn reset(&mut self) {
        self.forget_plan();
        self.in_flight.clear();
        if let Some(e) = &mut self.delay_estimator {
            *e = DelayEstimator::new(self.config.mpc.delay_periods);
        }
        if let Some(f) = &mut self.friction {
            f.reset();
            self.solver
                .problem_mut()
                .set_friction_mu(self.config.object.mu);
        }
        if let Some((_, tracker)) = &mut self.path {
            *tracker = PathTracker::new();
        }
    }

    /// Forgets the previous plan (warm start, fallback, restarts and
    /// progress watch) and the route of a pose goal: the next step starts
    /// cold.
    fn forget_plan(&mut self) {
        self.forget_solution();
        self.route_goal = None;
        self.route = Route::Unplanned;
        self.reroutes = 0;
    }

    /// Forgets what the solver's problem instance had (warm start,
    /// fallback, restarts and progress watch), not the route.
    fn forget_solution(&mut self) {
        self.warm_source = None;
        self.fallback = None;
        self.restart_cooldown = 0;
        self.skipped = 0;
        self.goal = None;
        self.progress.reset();
    }

    /// The friction estimator's observation of the measured `state` (one
    /// period after the last step's); the problem plans with its estimate.
    /// `None` when adaptation is off.
    fn adapt(&mut self, state: &State) -> Option<f64> {
        let mu = self.friction.as_mut()?.observe(state).mu;
        self.solver.problem_mut().set_friction_mu(mu);
        Some(mu)
    }

    /// The current friction estimate, when adaptation is on.
    pub fn friction_mu(&self) -> Option<f64> {
        self.friction.as_ref().map(FrictionEstimator::mu)
    }

    /// Clamps the measured state into the OCP's bounds.
    fn adjust(&self, state: &State) -> (State, Vec<Adjustment>) {
        let (lower, upper) = self.solver.problem().bounds();
        let x1 = x_index(1);
        let mut x = *state;
        let mut adjustments = Vec::new();
        for i in [ix::V, ix::OMEGA, ix::PHI, ix::D] {
            let used = x[i].clamp(lower[x1 + i], upper[x1 + i]);
            if used != x[i] {
                adjustments.push(Adjustment {
                    field: STATE_NAMES[i],
                    measured: x[i],
                    used,
                });
                x[i] = used;
            }
        }
        (x, adjustments)
    }

    /// One control step: plan from `state` towards the object goal
    /// `[x, y, θ]` and return the command to send now.
    pub fn step(&mut self, state: &State, goal: [f64; 3]) -> Result<StepOutput, ControllerError> {
        self.observe_delay(state);
        let mut out = self.step_goal(state, goal)?;
        self.sent(&mut out);
        Ok(out)
    }

    fn step_goal(&mut self, state: &State, goal: [f64; 3]) -> Result<StepOutput, ControllerError> {
        if self.config.mpc.route_speed > 0.0 {
            if let Some(out) = self.step_route(state, goal)? {
                return Ok(out);
            }
        }
        self.use_problem(false)?;
        let object = self.solver.problem().model().object_pose(state);
        let distance = (goal[0] - object[0]).hypot(goal[1] - object[1]);
        self.solve_step(state, goal, distance, true, Some(goal))
    }

    /// One control step along the path of [`Controller::set_path`] (an
    /// error without one).
    pub fn step_path(&mut self, state: &State) -> Result<StepOutput, ControllerError> {
        let Some((path, tracker)) = &mut self.path else {
            return Err(ControllerError::Config(freepush_model::ParamError::new(
                "path",
                "a path step needs a path",
            )));
        };
        let path = path.clone();
        let object = self.solver.problem().model().object_pose(state);
        let status = tracker.observe(&path, [object[0], object[1]]);
        self.observe_delay(state);
        let weight = self.config.mpc.path_weight;
        let mut out = self.track(state, &path, status, weight, None)?;
        out.path = Some(status);
        self.sent(&mut out);
        Ok(out)
    }

    /// Tells the controller which commands were sent for the last periods
    /// (up to [`MAX_DELAY_PERIODS`], oldest first): the caller's record,
    /// when it answered some periods itself, as a stop at the goal. By
    /// default the controller keeps its own.
    pub fn set_in_flight(&mut self, commands: &[Command]) {
        let recent = &commands[commands.len().saturating_sub(MAX_DELAY_PERIODS)..];
        self.in_flight.clear();
        self.in_flight.extend(recent.iter().copied());
        if let Some(e) = &mut self.delay_estimator {
            e.correct_recent(recent.iter().map(|c| [c.v, c.omega]));
        }
    }

    /// Periods went by that this controller did not step (its caller
    /// answered them, or dropped their observations): the delay estimate's
    /// record of consecutive periods starts again (the estimate stays).
    pub fn forget_delay_history(&mut self) {
        if let Some(e) = &mut self.delay_estimator {
            e.reset();
        }
    }

    /// The actuation delay planned for, periods: the estimate, or the
    /// configured `mpc.delay_periods`.
    pub fn delay_periods(&self) -> usize {
        self.delay_estimator
            .as_ref()
            .map_or(self.config.mpc.delay_periods, DelayEstimator::delay)
    }

    /// The robot velocity a step's observation reports, for the delay
    /// estimate (before the step plans).
    fn observe_delay(&mut self, state: &State) {
        if let Some(e) = &mut self.delay_estimator {
            e.observe(state[ix::V], state[ix::OMEGA]);
        }
    }

    /// Records the command of a step as sent, and the delay it was
    /// planned for.
    fn sent(&mut self, out: &mut StepOutput) {
        let command = out.command;
        out.delay_periods = self.delay_periods();
        if let Some(e) = &mut self.delay_estimator {
            e.sent(command.v, command.omega);
        }
        self.in_flight.push_back(command);
        while self.in_flight.len() > MAX_DELAY_PERIODS {
            self.in_flight.pop_front();
        }
    }

    /// The state [`Controller::delay_periods`] periods after the measured
    /// `state`, when the command of this step will take effect: the model
    /// rolled on under the commands in flight (a period whose command is
    /// not known, before the first, holds the measured velocity, as a
    /// robot's velocity loop does until a command arrives).
    fn predict(&self, state: &State) -> State {
        let k = self.delay_periods();
        let model = self.solver.problem().model();
        let (dt, substeps) = (self.config.mpc.dt, self.config.mpc.substeps);
        let known = k.min(self.in_flight.len());
        let mut x = *state;
        let held = Command {
            v: state[ix::V],
            omega: state[ix::OMEGA],
        };
        let in_flight = self
            .in_flight
            .range(self.in_flight.len() - known..)
            .copied();
        for c in std::iter::repeat_n(held, k - known).chain(in_flight) {
            x = model.track_velocity(&x, c.v, c.omega, dt, substeps);
        }
        x
    }

    /// A pose-goal step along a route
    /// ([`crate::config::MpcSettings::route_speed`]): a new goal gets a
    /// route from where the box is along the robot's heading (the direction
    /// it pushes), tracked as a path is, so the box is brought in at the
    /// route's speed instead of by the end of a receding horizon. `None`
    /// when the goal is planned with the terminal cost instead.
    fn step_route(
        &mut self,
        state: &State,
        goal: [f64; 3],
    ) -> Result<Option<StepOutput>, ControllerError> {
        let object = self.solver.problem().model().object_pose(state);
        if let Some(g) = self.route_goal.replace(goal) {
            if (g[0] - goal[0]).hypot(g[1] - goal[1]) > GOAL_CHANGE {
                self.forget_solution();
                self.route = Route::Unplanned;
                self.reroutes = 0;
            }
        }
        let mut rerouted = false;
        if matches!(self.route, Route::Unplanned) {
            self.route = self.plan_route(state, goal);
        } else if matches!(self.route, Route::Terminal)
            && self.progress.stalled
            && self.reroutes < MAX_REROUTES
        {
            // The box stalled under the terminal cost (it passed beside the
            // goal and ran on, or the terminal cost parks it): a new route
            // from where it is loops round to the goal. The count holds
            // also when none is drawn, so the check is not made every step.
            self.reroutes += 1;
            let route = self.plan_route(state, goal);
            if matches!(route, Route::Following { .. }) {
                rerouted = true;
                self.forget_solution();
                self.route = route;
            }
        }
        let Route::Following {
            path: route,
            tracker,
            tight,
            swung,
        } = &mut self.route
        else {
            return Ok(None);
        };
        let route = route.clone();
        let status = tracker.observe(&route, [object[0], object[1]]);
        let off_tight = *tight && status.lateral_error.abs() > TIGHT_ROUTE_OFF;
        if status.remaining < ROUTE_END || off_tight {
            // The box has come to the end of the route without reaching the
            // goal (it passed beside it), or has swung wide of a tight turn:
            // the terminal cost finishes.
            self.route = Route::Terminal;
            return Ok(None);
        }
        let (approach, calm) = route_approach(
            self.config.mpc.route_approach_length,
            status,
            state[ix::PHI],
            *swung,
        );
        *swung = !calm;
        let slow = status.remaining < SLOW_FINISH_LENGTH
            && status.lateral_error.abs() > SLOW_FINISH_OFFSET * self.goal_tolerance;
        let weight = self.config.mpc.route_weight;
        let route_goal = RouteGoal {
            goal,
            approach,
            slow,
        };
        let mut out = self.track(state, &route, status, weight, Some(route_goal))?;
        out.rerouted = rerouted;
        Ok(Some(out))
    }

    /// How a pose goal is planned from `state`: a route from where the box
    /// is along the robot's heading (the direction it pushes), or the
    /// terminal cost.
    fn plan_route(&self, state: &State, goal: [f64; 3]) -> Route {
        let object = self.solver.problem().model().object_pose(state);
        let start = [object[0], object[1], state[ix::THETA]];
        let radius = self.config.mpc.route_radius;
        let speed = self.config.mpc.route_speed;
        let target = [goal[0], goal[1]];
        let bearing = freepush_model::contact::wrap_angle(
            (goal[1] - start[1]).atan2(goal[0] - start[0]) - start[2],
        );
        // A goal inside the turning circle but ahead of the box gets a
        // tighter turn, a little tighter than the arc that ends on it so
        // that the route ends straight, followed slower where the robot
        // could not turn it at the route's speed; one beside or
        // behind it gets a route that goes straight on first (BENCHMARKS.md
        // section 4).
        let tight = freepush_config::path::inside_turn(start, target, radius)
            && bearing.abs() < LEAD_IN_BEARING;
        let (radius, speed) = if tight {
            let distance = (target[0] - start[0]).hypot(target[1] - start[1]);
            let tight = TIGHT_TURN * distance / (2.0 * bearing.abs().sin().max(1e-9));
            // Slower on a turn the robot could not follow at the route's
            // speed; the terminal cost if that is much slower.
            let turnable = TIGHT_SPEED * tight * self.config.robot.omega_max;
            let slowed = speed.min(turnable);
            ((slowed >= TIGHT_MIN_SPEED * speed).then_some(tight), slowed)
        } else {
            (Some(radius), speed)
        };
        radius
            .and_then(|r| freepush_config::path::route(start, target, r))
            .and_then(|points| BoxPath::new(points, None, speed, PathFinish::Stop).ok())
            .map_or(Route::Terminal, |path| Route::Following {
                path: Arc::new(path),
                tracker: PathTracker::new(),
                tight,
                swung: false,
            })
    }

    /// The tracking step of a path or a route, the box at `status` on it,
    /// `weight` the weight across it; `route` the goal of a route and its
    /// approach this step (`None` for a path).
    fn track(
        &mut self,
        state: &State,
        path: &BoxPath,
        status: PathStatus,
        weight: f64,
        route: Option<RouteGoal>,
    ) -> Result<StepOutput, ControllerError> {
        self.use_problem(true)?;
        let pose_goal = route.map(|r| r.goal);
        let (n, dt) = (self.config.mpc.horizon, self.config.mpc.dt);
        let lag_weight = weight * self.config.mpc.path_lag_fraction;
        let run_through = path.finish() == PathFinish::Stop;
        let end = path.end_goal();
        let length = path.length();
        // The reference at arc length s, `straight` there: on the path, or
        // past its end.
        let contact_weight = self.config.mpc.contact_angle_weight;
        let reference = |s: f64, straight: bool| -> Reference {
            if s <= length {
                Reference {
                    point: path.point_at(s),
                    heading: path.heading_at(s),
                    lateral_weight: weight,
                    lag_weight,
                    contact_weight: if straight { contact_weight } else { 0.0 },
                }
            } else if run_through {
                let (sin, cos) = end[2].sin_cos();
                Reference {
                    point: [end[0] + (s - length) * cos, end[1] + (s - length) * sin],
                    heading: end[2],
                    lateral_weight: weight,
                    lag_weight,
                    contact_weight,
                }
            } else {
                Reference {
                    point: [end[0], end[1]],
                    heading: end[2],
                    lateral_weight: 0.0,
                    lag_weight: 0.0,
                    contact_weight,
                }
            }
        };
        // A route's finish: heavier weights over its last metres, so the
        // box closes its lateral offset before it passes the goal.
        let finish_from = match pose_goal {
            Some(_) if self.config.mpc.route_finish_length > 0.0 => {
                length - self.config.mpc.route_finish_length
            }
            _ => f64::INFINITY,
        };
        let finish_factor = self.config.mpc.route_finish_factor;
        let delay = self.delay_periods();
        // A route runs at its cruise speed on the straight; a path at its
        // own speed throughout.
        let profile = match route {
            Some(r) => {
                let profile =
                    SpeedProfile::route(path, self.config.route_cruise_speed(), r.approach);
                if r.slow {
                    profile.at_most(SLOW_FINISH_SPEED)
                } else {
                    profile
                }
            }
            None => SpeedProfile::constant(path),
        };
        // Whether the path is straight is judged once per reference: its
        // contact weight and the speed on to the next one both need it.
        let mut s = status.progress;
        let mut straight = straight_at(path, s);
        let advance = |s: &mut f64, straight: &mut bool| {
            *s += profile.speed_at(*s, *straight) * dt;
            *straight = straight_at(path, *s);
        };
        for _ in 0..delay {
            advance(&mut s, &mut straight);
        }
        let refs = self.solver.problem_mut().references_mut();
        for r in refs.iter_mut() {
            // The plan starts `delay_periods` after the measured box.
            advance(&mut s, &mut straight);
            *r = reference(s, straight);
            if s > finish_from {
                r.lateral_weight *= finish_factor;
                r.lag_weight *= finish_factor;
            }
        }
        // The terminal goal: the last reference, or the end of a path that
        // holds it once the horizon reaches past it.
        let s_end = s;
        let last = refs[n - 1];
        let goal = if s_end <= length || run_through {
            [last.point[0], last.point[1], last.heading]
        } else {
            end
        };
        // Stalling is judged on what is left of the path, not on the
        // distance to a reference that moves with the box.
        let left = status.remaining + status.lateral_error;
        self.solve_step(state, goal, left, false, pose_goal)
    }

    /// The step of a pose goal or a path: `stall_distance` is what the
    /// box's progress is judged on; `reset_on_goal_change` restarts cold
    /// when the goal moves (the pose goal's rule; a path's reference moves
    /// on every step); `pose_goal`, the goal of a pose-goal step (a route's
    /// too), keys its cold-start templates (a path has none).
    fn solve_step(
        &mut self,
        state: &State,
        goal: [f64; 3],
        stall_distance: f64,
        reset_on_goal_change: bool,
        pose_goal: Option<[f64; 3]>,
    ) -> Result<StepOutput, ControllerError> {
        let started = Instant::now();
        // The solver does not start an iteration that would end past its
        // deadline, but one can take longer than those before it, and the
        // plan and the reply come after the solve: keep a margin of the
        // budget for them, so that the step as a whole stays inside it.
        let budget_ms = self.config.mpc.deadline_ms;
        let margin_ms = STEP_MARGIN_MS.min(0.1 * budget_ms);
        let deadline = started + Duration::from_secs_f64((budget_ms - margin_ms) / 1e3);
        let friction_mu = self.adapt(state);
        let (x0, adjustments) = self.adjust(&self.predict(state));
        if let Some(g) = self.goal.replace(goal) {
            if reset_on_goal_change && (g[0] - goal[0]).hypot(g[1] - goal[1]) > GOAL_CHANGE {
                self.warm_source = None;
                self.skipped = 0;
                self.progress.reset();
            }
        }
        let stalled = self.progress.observe(stall_distance);
        {
            let p = self.solver.problem_mut();
            p.set_initial_state(x0);
            p.set_goal(goal);
        }
        let mut attempts = Attempts::default();

        // Only a cold start keeps or uses templates.
        let cold = self.warm_source.is_none();
        let tracking = self.solver.problem().is_tracking();
        let key = pose_goal
            .filter(|_| cold)
            .and_then(|g| Key::new(tracking, &x0, g));
        let mut templated = false;
        if let Some(source) = &self.warm_source {
            let steps = 1 + std::mem::take(&mut self.skipped);
            shift_solution(self.solver.problem(), source, &mut self.warm, steps);
            let report = self.solver.solve_with_budget(
                Start::Warm(&self.warm),
                Some(deadline),
                self.warm_budget(),
            )?;
            attempts.record(&report, self.solver.solution());
        } else if let Some(key) = &key {
            let horizon = self.solver.problem().horizon();
            let found = lock(&self.templates).start_for(key, horizon, &mut self.warm);
            if found {
                templated = true;
                // Half the budget at most: a template that turns out a poor
                // start leaves the rollouts time for theirs.
                let half = started + deadline.saturating_duration_since(started) / 2;
                let report = self.solver.solve_with_budget(
                    Start::Warm(&self.warm),
                    Some(half),
                    self.warm_budget(),
                )?;
                attempts.record(&report, self.solver.solution());
            }
        }
        // Restart from rolled-out guesses when there is no usable warm
        // solution, or when it parks the robot short of the goal.
        let restart = match &attempts.best {
            Some((_, sol)) if self.is_stuck(&sol.x) => {
                self.restart_cooldown = self.restart_cooldown.saturating_sub(1);
                self.restart_cooldown == 0
            }
            Some(_) => false,
            None => true,
        };
        if restart {
            let mut last_solve = Duration::ZERO;
            for turn in self.guess_order(&x0, goal) {
                let left = deadline.saturating_duration_since(Instant::now());
                // Stop at the first plan that moves the box: the guesses are
                // ordered by promise, and every further solve delays the other
                // sessions on this worker. Otherwise start another guess only
                // if a solve like the last one still fits.
                if let Some((_, sol)) = &attempts.best {
                    if !self.is_stuck(&sol.x) || left < last_solve * 3 / 2 {
                        break;
                    }
                }
                if left < MIN_RESTART_SOLVE {
                    break;
                }
                self.set_guess(turn);
                let report = self.solver.solve_with_budget(
                    Start::Primal(&self.guess),
                    Some(deadline),
                    self.cold_budget(),
                )?;
                last_solve = report.solve_time;
                attempts.record(&report, self.solver.solution());
            }
            if let Some((_, sol)) = &attempts.best {
                if self.is_stuck(&sol.x) {
                    self.restart_cooldown = RESTART_COOLDOWN;
                }
            }
        }

        let solve_time = attempts.time;
        let mut out = StepOutput {
            command: Command::default(),
            source: CommandSource::Stop,
            status: attempts.last_status.unwrap_or(Status::Failed),
            iterations: attempts.iterations,
            solves: attempts.solves,
            restarted: restart,
            stalled,
            rerouted: false,
            templated,
            solve_time,
            // A miss is a step whose command could not come from a fresh plan
            // because the deadline cut its solves.
            deadline_missed: attempts.deadline_hit && attempts.best.is_none(),
            cost: f64::NAN,
            plan: Plan::default(),
            adjustments,
            path: None,
            friction_mu,
            delay_periods: 0,
        };
        if let Some((report, solution)) = attempts.best {
            let plan = self.plan_of(&solution.x);
            out.command = Command {
                v: plan.states[1][ix::V],
                omega: plan.states[1][ix::OMEGA],
            };
            out.source = CommandSource::Plan;
            out.status = report.status;
            out.cost = report.objective;
            out.plan = plan.clone();
            // A converged cold start that moves the box is a template for
            // later ones (a stuck plan would teach them to stay put).
            let kept = match report.status {
                Status::Converged => true,
                Status::Acceptable => self.seeding,
                _ => false,
            };
            if let Some(key) = key.filter(|_| kept) {
                if !self.is_stuck(&solution.x) {
                    if self.seeding {
                        self.templates().insert_seed(key, &solution);
                    } else {
                        self.templates().insert(key, &solution);
                    }
                }
            }
            self.warm_source = Some(solution);
            self.fallback = Some(Fallback { plan, age: 0 });
        } else {
            if let Some(partial) = attempts.partial {
                self.warm_source = Some(partial);
            }
            self.fall_back(&mut out);
        }
        Ok(out)
    }

    /// Answers a step without solving, for a step whose budget was used up
    /// before it started (queued behind other work): the previous plan's
    /// next step, or a stop. A cut solve would only degrade the warm start;
    /// skipping keeps it, and the next solve shifts it by the skipped steps.
    pub fn skip(&mut self, state: &State) -> StepOutput {
        self.observe_delay(state);
        let friction_mu = self.adapt(state);
        let (_, adjustments) = self.adjust(state);
        let mut out = StepOutput {
            command: Command::default(),
            source: CommandSource::Stop,
            status: Status::DeadlineReached,
            iterations: 0,
            solves: 0,
            restarted: false,
            stalled: false,
            rerouted: false,
            templated: false,
            solve_time: Duration::ZERO,
            deadline_missed: true,
            cost: f64::NAN,
            plan: Plan::default(),
            adjustments,
            path: None,
            friction_mu,
            delay_periods: 0,
        };
        if self.warm_source.is_some() {
            self.skipped += 1;
        }
        self.fall_back(&mut out);
        self.sent(&mut out);
        out
    }

    /// The previous plan's next step, or a stop when it is used up.
    fn fall_back(&mut self, out: &mut StepOutput) {
        if let Some(fb) = &mut self.fallback {
            fb.age += 1;
            if let Some(next) = fb.plan.states.get(fb.age + 1) {
                out.command = Command {
                    v: next[ix::V],
                    omega: next[ix::OMEGA],
                };
                out.source = CommandSource::PreviousPlan;
                out.plan = fb.plan.clone();
            } else {
                self.fallback = None;
            }
        }
    }

    /// The iteration budget of a warm-started solve (`mpc.warm_iterations`,
    /// `mpc.truncate_violation`); none when off.
    fn warm_budget(&self) -> Option<IterationBudget> {
        self.budget(self.config.mpc.warm_iterations)
    }

    /// The same for a solve from rolled-out guesses (`mpc.cold_iterations`).
    fn cold_budget(&self) -> Option<IterationBudget> {
        self.budget(self.config.mpc.cold_iterations)
    }

    fn budget(&self, iterations: u32) -> Option<IterationBudget> {
        (iterations > 0).then_some(IterationBudget {
            iterations,
            max_violation: self.config.mpc.truncate_violation,
        })
    }

    /// Whether a plan leaves the object nearly where it is although the
    /// goal is not reached (the turn-in-place stationary point).
    fn is_stuck(&self, w: &[f64]) -> bool {
        let p = self.solver.problem();
        let model = p.model();
        let goal = p.goal();
        let start = model.object_pose(p.initial_state());
        let end = model.object_pose(&p.state(w, p.horizon()));
        let motion = (end[0] - start[0]).hypot(end[1] - start[1]);
        let distance = (goal[0] - start[0]).hypot(goal[1] - start[1]);
        motion < STUCK_MOTION && distance > STUCK_DISTANCE
    }

    /// Turn directions of the restart guesses, the one towards the goal
    /// first, so that a deadline that cuts the round keeps the likeliest.
    fn guess_order(&self, x0: &State, goal: [f64; 3]) -> [f64; 3] {
        let bearing = freepush_model::contact::wrap_angle(
            (goal[1] - x0[ix::Y]).atan2(goal[0] - x0[ix::X]) - x0[ix::THETA],
        );
        if bearing > 0.2 {
            [1.0, 0.0, -1.0]
        } else if bearing < -0.2 {
            [-1.0, 0.0, 1.0]
        } else {
            [0.0, 1.0, -1.0]
        }
    }

    /// A rolled-out guess: accelerate to half speed while turning towards
    /// `turn · ω_max / 2`.
    fn set_guess(&mut self, turn: f64) {
        let robot = self.config.robot;
        let dt = self.config.mpc.dt;
        let policy = move |_k: usize, x: &State| {
            let v_target = robot.v_max / 2.0;
            let w_target = turn * robot.omega_max / 2.0;
            [(v_target - x[ix::V]) / dt, (w_target - x[ix::OMEGA]) / dt]
        };
        let mut guess = std::mem::take(&mut self.guess);
        self.solver.problem().rollout_into(&mut guess, &policy);
        self.guess = guess;
    }

    fn plan_of(&self, w: &[f64]) -> Plan {
        let p = self.solver.problem();
        let model = p.model();
        let n = p.horizon();
        let states: Vec<State> = (0..=n).map(|k| p.state(w, k)).collect();
        let controls: Vec<Control> = (0..n).map(|k| p.control(w, k)).collect();
        Plan {
            robot: states.iter().map(|x| [x[0], x[1], x[2]]).collect(),
            object: states.iter().map(|x| model.object_pose(x)).collect(),
            push_force: (0..n)
                .map(|k| model.push_force(&states[k], &controls[k]))
                .collect(),
            states,
            controls,
        }
    }
}

/// How fast a tracking step's reference moves along its path.
#[derive(Debug, Clone, Copy)]
struct SpeedProfile {
    /// The path's own speed, m/s.
    speed: f64,
    /// Speed on the straight parts before `approach_from`, m/s.
    cruise: f64,
    /// Arc length from which the path's own speed holds again, m.
    approach_from: f64,
}

impl SpeedProfile {
    /// The path's speed throughout.
    fn constant(path: &BoxPath) -> Self {
        Self {
            speed: path.speed(),
            cruise: path.speed(),
            approach_from: f64::NEG_INFINITY,
        }
    }

    /// A route's (`mpc.route_cruise_speed`): `cruise` on the straight parts
    /// up to `approach` before the end, the route's own speed on its turns
    /// (where the robot's turn rate bounds how fast the box can follow)
    /// and over the approach (where the box's lateral swing must die down
    /// before the goal).
    fn route(path: &BoxPath, cruise: f64, approach: f64) -> Self {
        Self {
            speed: path.speed(),
            cruise,
            approach_from: path.length() - approach,
        }
    }

    /// The same, no faster than `limit` anywhere.
    fn at_most(self, limit: f64) -> Self {
        Self {
            speed: self.speed.min(limit),
            cruise: self.cruise.min(limit),
            ..self
        }
    }

    /// The reference's speed at arc length `s`, where the path is
    /// `straight` or not ([`straight_at`]).
    fn speed_at(&self, s: f64, straight: bool) -> f64 {
        if straight && s < self.approach_from {
            self.cruise
        } else {
            self.speed
        }
    }
}

/// The goal of a route step, the length of the route's approach this step
/// ([`route_approach`]), and whether the box is brought in slowly
/// ([`SLOW_FINISH_SPEED`]).
#[derive(Debug, Clone, Copy)]
struct RouteGoal {
    goal: [f64; 3],
    approach: f64,
    slow: bool,
}

/// The approach of a route this step, and whether the box is still calm:
/// `configured` (`mpc.route_approach_length`) unless the box, at `status`
/// on the route with the measured contact angle `phi`, has come within
/// [`CALM_LOOK`] of the approach calm and has not `swung` since.
fn route_approach(configured: f64, status: PathStatus, phi: f64, swung: bool) -> (f64, bool) {
    if swung || status.remaining >= configured + CALM_LOOK {
        return (configured, !swung);
    }
    let calm = status.lateral_error.abs() < CALM_LATERAL && phi.abs() < CALM_PHI;
    (if calm { 0.0 } else { configured }, calm)
}

/// Whether `path` is straight at arc length `s`: its direction changes by
/// less than [`STRAIGHT_TURN`] between [`STRAIGHT_SPAN`] before and after.
fn straight_at(path: &BoxPath, s: f64) -> bool {
    let turn = freepush_model::contact::wrap_angle(
        path.heading_at(s + STRAIGHT_SPAN) - path.heading_at(s - STRAIGHT_SPAN),
    );
    turn.abs() < STRAIGHT_TURN
}

/// The templates, locked. They are only a start: a panic that left them
/// half-updated leaves nothing that a solve would not repair.
fn lock(templates: &Mutex<Templates>) -> MutexGuard<'_, Templates> {
    templates.lock().unwrap_or_else(|e| e.into_inner())
}

/// Solves of one step and the best successful one.
#[derive(Default)]
struct Attempts {
    best: Option<(SolveReport, Solution)>,
    /// The least infeasible iterate of the failed solves.
    partial: Option<Solution>,
    partial_violation: f64,
    last_status: Option<Status>,
    iterations: u32,
    solves: u32,
    time: Duration,
    deadline_hit: bool,
}

impl Attempts {
    fn record(&mut self, report: &SolveReport, solution: &Solution) {
        self.iterations += report.iterations;
        self.solves += 1;
        self.time += report.solve_time;
        self.last_status = Some(report.status);
        if report.status == Status::DeadlineReached {
            self.deadline_hit = true;
        }
        let better = match &self.best {
            None => true,
            Some((b, _)) => report.objective < b.objective - 1e-9,
        };
        if !report.status.is_usable()
            && report.solution_updated
            && report.objective.is_finite()
            && (self.partial.is_none() || report.constraint_violation < self.partial_violation)
        {
            self.partial = Some(solution.clone());
            self.partial_violation = report.constraint_violation;
        }
        if report.status.is_usable() && better {
            match &mut self.best {
                Some((r, s)) => {
                    *r = report.clone();
                    s.clone_from(solution);
                }
                None => self.best = Some((report.clone(), solution.clone())),
            }
        }
    }
}

/// Appends `src` advanced by `k` blocks of `width`: every block moves `k`
/// earlier and the last one is repeated `k` times at the end.
fn shift_into(src: &[f64], dst: &mut Vec<f64>, width: usize, k: usize) {
    dst.extend_from_slice(&src[k * width..]);
    let last = &src[src.len() - width..];
    for _ in 0..k {
        dst.extend_from_slice(last);
    }
}

/// The previous solution advanced by `steps` intervals (the control periods
/// since it was computed): every block moves that many earlier, the tail
/// holds the last control, and the tail's states are rolled forward under
/// it so the final gaps start closed.
fn shift_solution(problem: &PushProblem, prev: &Solution, out: &mut Solution, steps: usize) {
    let n = problem.horizon();
    let k = steps.clamp(1, n);
    for (src, dst) in [
        (&prev.x, &mut out.x),
        (&prev.z_lower, &mut out.z_lower),
        (&prev.z_upper, &mut out.z_upper),
    ] {
        dst.clear();
        shift_into(src, dst, BLOCK, k);
    }
    // Multipliers: 9 gap rows per interval, then each group of rows the
    // problem has per interval (force; stable mode's two curvature rows).
    out.lambda.clear();
    shift_into(&prev.lambda[..NX * n], &mut out.lambda, NX, k);
    let mut start = NX * n;
    for width in problem.row_groups() {
        let group = &prev.lambda[start..start + width * n];
        shift_into(group, &mut out.lambda, width, k);
        start += width * n;
    }
    debug_assert_eq!(start, prev.lambda.len());
    let (lower, upper) = problem.bounds();
    for j in n - k..n {
        let next = problem.step(&problem.state(&out.x, j), &problem.control(&out.x, j));
        let xi = x_index(j + 1);
        for i in 0..NX {
            out.x[xi + i] = next[i].clamp(lower[xi + i], upper[xi + i]);
        }
    }
    debug_assert_eq!(u_index(n - 1) + NU + NX, out.x.len());
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_4;

    #[test]
    fn seeded_templates_start_a_first_step_from_rest_and_keep_its_outcome() {
        let mut config = Config::default();
        // No deadline cuts a solve, whatever else the machine runs.
        config.mpc.deadline_ms = 10_000.0;
        let mut seeded = Controller::new(config.clone()).unwrap();
        let kept = seeded.seed_templates().unwrap();
        // Most of the grid converges without the cold budget; what is not
        // kept is left to the rollouts.
        let grid = crate::template::seed_goals().len();
        assert!(kept * 2 > grid, "kept {kept} of {grid}");
        // A goal between the grid's points, from another pose: the moved
        // template starts the step, and the step's plan moves the box.
        let mut state: State = [0.0; NX];
        state[ix::X] = 1.0;
        state[ix::Y] = -2.0;
        state[ix::THETA] = 0.7;
        let object = seeded.solver.problem().model().object_pose(&state);
        let (s, c) = state[ix::THETA].sin_cos();
        let (ahead, left) = (1.6, 0.6);
        let goal = [
            object[0] + c * ahead - s * left,
            object[1] + s * ahead + c * left,
            1.0,
        ];
        let out = seeded.step(&state, goal).unwrap();
        assert!(out.templated);
        assert_eq!(out.source, CommandSource::Plan);
        let mut rollout = Controller::new(config).unwrap();
        let cold = rollout.step(&state, goal).unwrap();
        assert!(!cold.templated);
        // Fewer iterations to a plan that pushes the box the same way (the
        // same first command up to what the cut cold start leaves open).
        assert!(out.iterations < cold.iterations, "{out:?} {cold:?}");
        assert!(
            (out.command.v - cold.command.v).abs() < 0.05,
            "{out:?} {cold:?}"
        );
        assert!(
            (out.command.omega - cold.command.omega).abs() < 0.2,
            "{out:?} {cold:?}"
        );
    }

    #[test]
    fn steps_report_the_friction_they_planned_with_only_when_adapting() {
        let state: State = [0.0; NX];
        let goal = [1.5, 0.0, 0.0];
        let mut off = Controller::new(Config::default()).unwrap();
        assert_eq!(off.step(&state, goal).unwrap().friction_mu, None);
        assert_eq!(off.friction_mu(), None);
        let mut config = Config::default();
        config.adaptation.enabled = true;
        let mut on = Controller::new(config.clone()).unwrap();
        // At rest nothing is learnt: the configured μ.
        let out = on.step(&state, goal).unwrap();
        assert_eq!(out.friction_mu, Some(config.object.mu));
        assert_eq!(on.solver.problem().model().object.mu, config.object.mu);
    }

    #[test]
    fn a_delayed_robot_is_planned_from_where_the_commands_in_flight_take_it() {
        let mut config = Config::default();
        config.mpc.delay_periods = 1;
        config.mpc.estimate_delay = false;
        let mut c = Controller::new(config.clone()).unwrap();
        let model = config.model();
        let (dt, substeps) = (config.mpc.dt, config.mpc.substeps);
        let mut state: State = [0.0; NX];
        state[ix::V] = 0.2;
        state[ix::OMEGA] = -0.1;
        // Before any command: the robot's velocity loop holds its velocity.
        let held = model.track_velocity(&state, 0.2, -0.1, dt, substeps);
        assert_eq!(c.predict(&state), held);
        assert!(held[ix::X] > 0.015, "{held:?}");
        // Only the last `delay_periods` commands are still in flight.
        let older = Command { v: 0.3, omega: 0.5 };
        let last = Command { v: 0.1, omega: 0.3 };
        c.set_in_flight(&[older, last]);
        assert_eq!(
            c.predict(&state),
            model.track_velocity(&state, last.v, last.omega, dt, substeps)
        );
        // A step's command is the next one in flight.
        let out = c.step(&state, [1.5, 0.0, 0.0]).unwrap();
        assert_eq!(out.delay_periods, 1);
        assert_eq!(c.in_flight.back(), Some(&out.command));
        assert_eq!(
            c.predict(&state),
            model.track_velocity(&state, out.command.v, out.command.omega, dt, substeps)
        );
        // Without a delay the measured state is planned from as it is.
        config.mpc.delay_periods = 0;
        let mut none = Controller::new(config).unwrap();
        none.set_in_flight(&[last]);
        assert_eq!(none.predict(&state), state);
        assert_eq!(none.step(&state, [1.5, 0.0, 0.0]).unwrap().delay_periods, 0);
    }

    #[test]
    fn the_delay_is_planned_for_as_estimated() {
        let mut c = Controller::new(Config::default()).unwrap();
        assert_eq!(c.delay_periods(), 0);
        // A robot whose velocity reports lag the commands by two periods.
        let command = |k: usize| Command {
            v: 0.15 + 0.1 * (k as f64 * 0.4).sin(),
            omega: 0.4 * (k as f64 * 0.3).cos(),
        };
        let mut sent = Vec::new();
        for k in 0..crate::delay::WINDOW + 10 {
            let applied = k.checked_sub(3).map_or(Command::default(), command);
            let mut state: State = [0.0; NX];
            state[ix::V] = applied.v;
            state[ix::OMEGA] = applied.omega;
            // The estimate is fed the commands the caller sent, not the
            // controller's own (a session's record overrides them).
            c.set_in_flight(&sent);
            c.skip(&state);
            sent.push(command(k));
        }
        c.set_in_flight(&sent);
        assert_eq!(c.delay_periods(), 2);
        // A reset (the next run may be another robot) starts again from the
        // configured delay, with no commands in flight: the bench runs
        // every scenario on one controller, and a nominal row after a
        // delayed one was planned for that delay.
        c.reset();
        assert_eq!(c.delay_periods(), 0);
        assert!(c.in_flight.is_empty());
    }

    /// A route from the origin, facing +x, to a goal 45° to the left and
    /// 1.5 m away, at 0.2 m/s: an arc of 0.6 m radius (about 0.57 m
    /// long), then a line of about 0.99 m. Also the arc's length.
    fn left45_route() -> (BoxPath, f64) {
        let goal = [1.5 * FRAC_PI_4.cos(), 1.5 * FRAC_PI_4.sin()];
        let points = freepush_config::path::route([0.0; 3], goal, 0.6).unwrap();
        let path = BoxPath::new(points, None, 0.2, PathFinish::Stop).unwrap();
        let arc = 0.6 * path.heading_at(path.length());
        (path, arc)
    }

    #[test]
    fn a_route_is_straight_on_its_line_and_not_on_its_arc() {
        let (path, arc) = left45_route();
        assert!((0.5..0.65).contains(&arc), "{arc}");
        for s in [0.1, 0.3, arc - 0.15] {
            assert!(!straight_at(&path, s), "on the arc at {s}");
        }
        for s in [
            arc + 0.15,
            arc + 0.5,
            path.length() - 0.05,
            path.length() + 1.0,
        ] {
            assert!(straight_at(&path, s), "on the line at {s}");
        }
    }

    #[test]
    fn the_contact_weight_is_set_where_a_route_is_straight_and_only_there() {
        let mut config = Config::default();
        config.mpc.contact_angle_weight = 0.5;
        let state: State = [0.0; NX];
        let box_at = config.model().object_pose(&state);
        let weights = |c: &mut Controller| -> Vec<f64> {
            assert!(c.solver.problem().is_tracking());
            let refs = c.solver.problem_mut().references_mut();
            refs.iter().map(|r| r.contact_weight).collect()
        };
        // Straight ahead: the route is a line, weighed all along.
        let mut c = Controller::new(config.clone()).unwrap();
        c.step(&state, [box_at[0] + 1.5, box_at[1], 0.0]).unwrap();
        assert!(weights(&mut c).iter().all(|&w| w == 0.5));
        // 45° to the left: the horizon begins on the route's arc, free,
        // and ends on its line, weighed.
        let goal = [
            box_at[0] + 1.5 * FRAC_PI_4.cos(),
            box_at[1] + 1.5 * FRAC_PI_4.sin(),
            0.0,
        ];
        let mut c = Controller::new(config).unwrap();
        c.step(&state, goal).unwrap();
        let w = weights(&mut c);
        assert_eq!(w[0], 0.0, "{w:?}");
        assert_eq!(w[w.len() - 1], 0.5, "{w:?}");
        // 0, the paper's cost: none anywhere.
        let mut off = Config::default();
        off.mpc.contact_angle_weight = 0.0;
        let mut c = Controller::new(off).unwrap();
        c.step(&state, goal).unwrap();
        assert!(weights(&mut c).iter().all(|&w| w == 0.0));
    }

    #[test]
    fn a_route_cruises_on_its_line_and_slows_on_its_arc_and_its_approach() {
        let (path, arc) = left45_route();
        let profile = SpeedProfile::route(&path, 0.3, 0.5);
        let step = |s: f64| profile.speed_at(s, straight_at(&path, s));
        for s in [0.05, 0.3, arc - 0.15] {
            assert!((step(s) - 0.2).abs() < 1e-12, "on the arc at {s}");
        }
        for s in [arc + 0.15, path.length() - 0.55] {
            assert!((step(s) - 0.3).abs() < 1e-12, "on the line at {s}");
        }
        for s in [path.length() - 0.45, path.length(), path.length() + 0.5] {
            assert!((step(s) - 0.2).abs() < 1e-12, "on the approach at {s}");
        }
        // A path keeps its own speed everywhere.
        let constant = SpeedProfile::constant(&path);
        for s in [0.05, arc + 0.15, path.length()] {
            let speed = constant.speed_at(s, straight_at(&path, s));
            assert!((speed * 0.1 - 0.02).abs() < 1e-12);
        }
    }

    #[test]
    fn a_calm_box_near_the_end_of_its_route_needs_no_approach() {
        let at = |remaining: f64, lateral_error: f64| PathStatus {
            progress: 1.0,
            remaining,
            lateral_error,
            end_distance: remaining,
        };
        let deg = std::f64::consts::PI / 180.0;
        // Farther out the approach stays, calm or not.
        assert_eq!(route_approach(0.5, at(1.2, 0.0), 0.0, false), (0.5, true));
        // Within the look-ahead, calm: none.
        assert_eq!(
            route_approach(0.5, at(0.9, 0.01), 2.0 * deg, false),
            (0.0, true)
        );
        assert_eq!(
            route_approach(0.5, at(0.3, -0.01), -2.0 * deg, false),
            (0.0, true)
        );
        // Off the line, or turned on the robot: the approach, and it stays.
        assert_eq!(route_approach(0.5, at(0.9, 0.03), 0.0, false), (0.5, false));
        assert_eq!(
            route_approach(0.5, at(0.9, 0.0), 5.0 * deg, false),
            (0.5, false)
        );
        assert_eq!(route_approach(0.5, at(0.3, 0.0), 0.0, true), (0.5, false));
        assert_eq!(route_approach(0.5, at(1.2, 0.0), 0.0, true), (0.5, false));
    }

    #[test]
    fn a_box_off_its_line_at_the_end_of_its_route_is_brought_in_slowly() {
        // A straight route 0.3 m ahead, then the box 0.1 m from its end and
        // 3 cm off the line: slowed within 0.03 m of tolerance (3 cm is
        // more than 0.73 of it), not within the default 0.05 m.
        let state: State = [0.0; NX];
        let spacing = |tolerance: f64| -> Vec<f64> {
            let mut c = Controller::new(Config::default()).unwrap();
            c.set_goal_tolerance(tolerance).unwrap();
            let box_at = c.config().model().object_pose(&state);
            let goal = [box_at[0] + 0.3, box_at[1], 0.0];
            c.step(&state, goal).unwrap();
            let mut near = state;
            near[ix::X] = 0.2;
            near[ix::Y] = 0.03;
            c.step(&near, goal).unwrap();
            let refs = c.solver.problem_mut().references_mut();
            refs.windows(2)
                .map(|w| (w[1].point[0] - w[0].point[0]).hypot(w[1].point[1] - w[0].point[1]))
                .collect()
        };
        let slow = spacing(0.03);
        assert!(slow.iter().all(|&d| (d - 0.008).abs() < 1e-9), "{slow:?}");
        let approach = spacing(0.05);
        assert!(
            approach.iter().all(|&d| (d - 0.02).abs() < 1e-9),
            "{approach:?}"
        );
        let mut c = Controller::new(Config::default()).unwrap();
        assert!(c.set_goal_tolerance(0.0).is_err());
    }

    #[test]
    fn a_straight_route_spaces_its_references_at_the_cruise_speed() {
        // Straight ahead 2 m from rest: the horizon's 5 s at 0.3 m/s reach
        // 1.5 m, short of the approach's last 0.5 m.
        let config = Config::default();
        assert_eq!(config.route_cruise_speed(), config.robot.v_max);
        let state: State = [0.0; NX];
        let box_at = config.model().object_pose(&state);
        let spacing = |config: Config| -> Vec<f64> {
            let mut c = Controller::new(config).unwrap();
            c.step(&state, [box_at[0] + 2.0, box_at[1], 0.0]).unwrap();
            let refs = c.solver.problem_mut().references_mut();
            refs.windows(2)
                .map(|w| (w[1].point[0] - w[0].point[0]).hypot(w[1].point[1] - w[0].point[1]))
                .collect()
        };
        let cruise = spacing(config.clone());
        assert!(
            cruise.iter().all(|&d| (d - 0.03).abs() < 1e-9),
            "{cruise:?}"
        );
        // Cruise at the route's speed: one speed throughout.
        let mut one = config;
        one.mpc.route_cruise_speed = Some(one.mpc.route_speed);
        let one = spacing(one);
        assert!(one.iter().all(|&d| (d - 0.02).abs() < 1e-9), "{one:?}");
    }

    #[test]
    fn a_box_that_comes_no_closer_for_a_second_is_stalled() {
        let mut p = Progress::default();
        // Closing in at 2 cm per step: never stalled.
        assert!((0..30).all(|k| !p.observe(1.0 - 0.02 * k as f64)));
        // Standing 5 cm short: stalled once a full window has passed.
        let stalled: Vec<bool> = (0..12).map(|_| p.observe(0.05)).collect();
        assert!(
            !stalled[..STALL_STEPS - 5].iter().any(|s| *s),
            "{stalled:?}"
        );
        assert!(stalled[STALL_STEPS..].iter().all(|s| *s), "{stalled:?}");
        // Within STALL_DISTANCE of the goal it is arrival, not a stall.
        assert!((0..20).all(|_| !p.observe(0.01)));
    }
}
