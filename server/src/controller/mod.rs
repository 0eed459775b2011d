//! The MPC controller: one warm-started OCP per robot, answering
//! `step(state, goal)` with the next velocity command and the plan behind
//! it. A step runs its stages in order ([`Controller::step`]):
//!
//! 1. [`observe`]: the measured state → the state the plan starts from
//!    (delay and friction estimates, prediction over the delay, clamping);
//! 2. [`goal`]: what the step plans towards (a pose goal along a route or
//!    under the terminal cost, or a path) and whether the box has stalled;
//! 3. [`reference`]: a tracking step's per-stage references and weights,
//!    a pure function of the goal stage's answer;
//! 4. [`solve`]: warm start → template → restarts → fallback, in budget;
//! 5. [`finish`] (inside the goal stage): how a route brings the box in —
//!    its approach, the slow finish, the hand-over to the terminal cost.
//!
//! Every number that shapes these stages and is not a user-facing setting
//! is in [`tuning`] ([`ControllerTuning`]).

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use freepush_config::{BoxPath, PathStatus};
use freepush_ipopt::{HessianMode, OptionValue, Options};
use freepush_model::State;

use crate::config::{Config, HessianStrategy, LinearSolver};
use crate::template::Templates;

mod finish;
mod goal;
mod observe;
mod output;
pub mod reference;
pub mod route;
mod solve;
pub mod tuning;

#[cfg(test)]
mod tests;

pub use goal::MissRule;
use goal::{Goals, PoseStep, RouteContext, Stall, Target};
pub use output::{Adjustment, Command, CommandSource, Miss, Plan, StepOutput};
use solve::{Solve, SolveInput};
pub use tuning::ControllerTuning;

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
        // about a quarter with the same outcomes
        // (docs/decisions/mumps-and-ipopt-options.md).
        //
        // Ipopt's defaults refine every solution of the KKT system at least
        // once and until its residual ratio is below 1e-10: two back-solves
        // per iteration here. With `tol` 1e-4 a ratio of 1e-8 is ample, and
        // one back-solve per iteration suffices; refinement still runs when
        // a solution is worse (docs/decisions/iteration-budgets.md).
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

pub struct Controller {
    config: Config,
    tuning: ControllerTuning,
    options: Options,
    observer: observe::Observer,
    goals: Goals,
    stall: Stall,
    solve: Solve,
    /// Object distance to the goal that counts as reached, m
    /// ([`Controller::set_goal_tolerance`]).
    goal_tolerance: f64,
    /// What a pose goal's miss does ([`Controller::set_miss_rule`]).
    miss: MissRule,
}

impl Controller {
    pub fn new(config: Config) -> Result<Self, ControllerError> {
        Self::with_tuning(config, ControllerTuning::default())
    }

    /// A controller with other than the default tuning (`bench --tuning`).
    pub fn with_tuning(config: Config, tuning: ControllerTuning) -> Result<Self, ControllerError> {
        config.validate()?;
        tuning.validate()?;
        let options = ipopt_options(&config);
        Ok(Self {
            solve: Solve::new(&config, &options, &tuning)?,
            observer: observe::Observer::new(&config, tuning.delay, tuning.friction),
            goals: Goals::new(),
            stall: Stall::default(),
            goal_tolerance: freepush_config::SessionSettings::default().goal_tolerance,
            miss: MissRule::default(),
            config,
            tuning,
            options,
        })
    }

    /// One control step: plan from `state` towards the object goal
    /// `[x, y, θ]` and return the command to send now.
    pub fn step(&mut self, state: &State, goal: [f64; 3]) -> Result<StepOutput, ControllerError> {
        self.observer.observe_delay(state);
        self.pose_step(state, goal)
    }

    /// The goal, reference and solve stages of a pose-goal step (the delay
    /// observed).
    fn pose_step(&mut self, state: &State, goal: [f64; 3]) -> Result<StepOutput, ControllerError> {
        let mut out = match self.pose_target(state, goal) {
            PoseStep::GivenUp(miss) => {
                // Given up: a stop, without a solve (its status is not read).
                let mut out = StepOutput::stop(freepush_ipopt::Status::Converged);
                out.miss = Some(miss);
                out
            }
            PoseStep::Plan(target) => self.plan(state, target)?,
        };
        (out.reroutes, out.reroute_travel) = self.goals.reroutes();
        Ok(self.sent(out))
    }

    /// One control step along the path of [`Controller::set_path`] (an
    /// error without one), the box at `status` on it. The progress is the
    /// session's, tracked once where its goal is judged (the server's front,
    /// a closed-loop run): a [`freepush_config::PathTracker`] of the path,
    /// restarted with it, observing the box of every state it is given
    /// ([`Controller::path_box`]).
    pub fn step_path(
        &mut self,
        state: &State,
        status: PathStatus,
    ) -> Result<StepOutput, ControllerError> {
        let Some(tracking) = self.goals.path_target(&self.config, status) else {
            return Err(ControllerError::Config(freepush_model::ParamError::new(
                "path",
                "a path step needs a path",
            )));
        };
        self.observer.observe_delay(state);
        let status = tracking.status;
        // The last metres of a path that stops are finished as a pose goal
        // on its end: a route there and the route's finish
        // ([`tuning::PathTuning::finish_length`]).
        let finish = self.tuning.path.finish_length;
        if tracking.path.finish() == freepush_config::PathFinish::Stop
            && finish > 0.0
            && status.remaining <= finish
        {
            let end = tracking.path.end_goal();
            let mut out = self.pose_step(state, end)?;
            out.path = Some(status);
            return Ok(out);
        }
        let mut out = self.plan(state, Target::Track(tracking))?;
        out.path = Some(status);
        Ok(self.sent(out))
    }

    /// Answers a step without solving, for a step whose budget was used up
    /// before it started (queued behind other work): the previous plan's
    /// next step, or a stop. A cut solve would only degrade the warm start;
    /// skipping keeps it, and the next solve shifts it by the skipped steps.
    pub fn skip(&mut self, state: &State) -> StepOutput {
        self.observer.observe_delay(state);
        let friction_mu = self.adapt(state);
        let (_, adjustments) = observe::clamp(self.solve.problem().bounds(), state);
        let mut out = self.solve.skip();
        out.adjustments = adjustments;
        out.friction_mu = friction_mu;
        self.sent(out)
    }

    /// The goal stage of a pose-goal step: along its route, the terminal
    /// cost (a moved goal or a new route forgets the plan), or a stop after
    /// a miss.
    fn pose_target(&mut self, state: &State, goal: [f64; 3]) -> PoseStep {
        let object = self.solve.problem().model().object_pose(state);
        if self.config.mpc.routes {
            if self.goals.route_goal_moved(goal, &self.tuning) {
                self.forget_solution();
            }
            let context = RouteContext {
                config: &self.config,
                tuning: &self.tuning,
                goal_tolerance: self.goal_tolerance,
                miss: self.miss,
            };
            let stalled = self.stall.stalled();
            let target = self
                .goals
                .route_target(state, object, goal, stalled, &context);
            if matches!(target, PoseStep::Plan(Target::Track(ref t)) if t.rerouted) {
                self.forget_solution();
            }
            target
        } else {
            PoseStep::Plan(Target::Terminal {
                goal,
                distance: (goal[0] - object[0]).hypot(goal[1] - object[1]),
            })
        }
    }

    /// Observe, reference and solve stages of a step towards `target` (the
    /// problem switched to the pose-goal or the tracking one it needs).
    fn plan(&mut self, state: &State, target: Target) -> Result<StepOutput, ControllerError> {
        let tracking = matches!(target, Target::Track(_));
        let mu = self.observer.friction_mu();
        if self
            .solve
            .use_problem(tracking, &self.config, &self.options, mu)?
        {
            self.stall.reset();
        }
        let started = Instant::now();
        // Observe: where the plan starts, when this step's command acts.
        let friction_mu = self.adapt(state);
        let predicted = self.observer.predict(self.solve.problem().model(), state);
        let (x0, adjustments) = observe::clamp(self.solve.problem().bounds(), &predicted);
        // Reference: what the box is asked to follow.
        let (goal, stall_distance, references, pose_goal, rerouted) = match &target {
            Target::Terminal { goal, distance } => (*goal, *distance, None, Some(*goal), false),
            Target::Track(t) => {
                let delay = self.observer.delay_periods();
                let refs = reference::references(t, &self.config, &self.tuning, delay);
                let pose_goal = t.route.map(|r| r.goal);
                (
                    refs.goal,
                    t.left(),
                    Some(refs.stages),
                    pose_goal,
                    t.rerouted,
                )
            }
        };
        if self.solve.goal_moved(goal, !tracking, &self.tuning) {
            self.stall.reset();
        }
        let stalled = self.stall.observe(stall_distance, &self.tuning.stall);
        // Solve.
        let input = SolveInput {
            started,
            x0,
            goal,
            references: references.as_deref(),
            pose_goal,
        };
        let mut out = self.solve.solve(input, &self.config, &self.tuning)?;
        out.stalled = stalled;
        out.rerouted = rerouted;
        out.adjustments = adjustments;
        out.friction_mu = friction_mu;
        Ok(out)
    }

    /// The friction estimator's observation of `state`, planned with from
    /// now on; `None` when adaptation is off.
    fn adapt(&mut self, state: &State) -> Option<f64> {
        let mu = self.observer.adapt(state)?;
        self.solve.set_friction_mu(mu);
        Some(mu)
    }

    /// Records the command of a step as sent, and the delay it was
    /// planned for.
    fn sent(&mut self, mut out: StepOutput) -> StepOutput {
        out.delay_periods = self.observer.delay_periods();
        self.observer.sent(out.command);
        out
    }

    /// Sets the path that [`Controller::step_path`] follows (its caller's
    /// progress on it starts again); `None` forgets it. The next step
    /// starts cold.
    pub fn set_path(&mut self, path: Option<Arc<BoxPath>>) {
        self.reset();
        self.goals.set_path(path);
    }

    pub fn path(&self) -> Option<&Arc<BoxPath>> {
        self.goals.path()
    }

    /// The box position a path's progress is tracked on for `state`: the
    /// box of the state the controller plans from (the observed box
    /// brought onto the contact), `[x, y]`.
    pub fn path_box(model: &freepush_model::Model, state: &State) -> [f64; 2] {
        let object = model.object_pose(state);
        [object[0], object[1]]
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub fn tuning(&self) -> &ControllerTuning {
        &self.tuning
    }

    /// Whether cold starts may begin from templates of earlier ones
    /// ([`crate::template`]; on by default). Off forgets them.
    pub fn use_templates(&mut self, on: bool) {
        self.templates().set_enabled(on);
    }

    /// The templates this controller keeps and uses, to share with others
    /// of the same configuration ([`Controller::share_templates`]).
    pub fn templates_handle(&self) -> Arc<Mutex<Templates>> {
        self.solve.templates_handle()
    }

    /// Keeps and uses `templates` from now on (those of a controller of the
    /// same configuration: a template is a solution of its OCP).
    pub fn share_templates(&mut self, templates: Arc<Mutex<Templates>>) {
        self.solve.share_templates(templates);
    }

    /// Fills this controller's templates as [`Controller::seed`] does for
    /// its configuration; returns how many templates they then hold.
    pub fn seed_templates(&self) -> Result<usize, ControllerError> {
        Self::seed_tuned(&self.config, self.tuning, self.templates_handle())
    }

    /// Fills `templates` with the first steps of `config` from rest towards
    /// the goals of [`crate::template::seed_goals`] (robot at the origin
    /// facing +x, the box ahead of it with d = 0 and φ = 0; each goal's
    /// heading 0), so that a session's first step from rest begins from a
    /// template although no cold start has converged before it: the cold
    /// iteration budget (`mpc.cold_iterations`) cuts most of them short,
    /// and only converged ones are kept. The solves run without that
    /// budget and with `tuning.solve.seed_deadline_ms`, on a controller of
    /// `config` that shares `templates`; solves that end converged or at
    /// Ipopt's acceptable level (100 × `mpc.tol`) are kept, stuck plans
    /// are not. Returns how many templates `templates` then holds.
    pub fn seed(
        config: &Config,
        templates: Arc<Mutex<Templates>>,
    ) -> Result<usize, ControllerError> {
        Self::seed_tuned(config, ControllerTuning::default(), templates)
    }

    fn seed_tuned(
        config: &Config,
        tuning: ControllerTuning,
        templates: Arc<Mutex<Templates>>,
    ) -> Result<usize, ControllerError> {
        let mut config = config.clone();
        config.mpc.deadline_ms = tuning.solve.seed_deadline_ms;
        config.mpc.cold_iterations = 0;
        let mut seeder = Controller::with_tuning(config, tuning)?;
        seeder.share_templates(templates);
        seeder.solve.seeding = true;
        let start: State = [0.0; freepush_model::NX];
        let object = seeder.solve.problem().model().object_pose(&start);
        for [x, y] in crate::template::seed_goals(&tuning.templates) {
            seeder.reset();
            seeder.step(&start, [object[0] + x, object[1] + y, 0.0])?;
        }
        let kept = seeder.templates().len();
        Ok(kept)
    }

    fn templates(&self) -> MutexGuard<'_, Templates> {
        self.solve.templates()
    }

    /// Takes a session's settings: its goal tolerance and miss rule
    /// ([`Controller::set_goal_tolerance`], [`Controller::set_miss_rule`]).
    /// `settings` are checked ones (the front's conversion ran
    /// [`freepush_config::SessionSettings::validate`]): they are not checked
    /// again.
    pub fn set_session(&mut self, settings: &freepush_config::SessionSettings) {
        debug_assert_eq!(settings.validate(), Ok(()));
        self.goal_tolerance = settings.goal_tolerance;
        self.miss = MissRule {
            on_miss: settings.on_miss,
            max_reroute_travel: settings.max_reroute_travel,
        };
    }

    /// Sets the object distance to the goal that counts as reached, m (the
    /// session's `goal_tolerance`; by default its default): a route's finish
    /// slows a box that would pass farther than that beside the goal
    /// ([`tuning::SlowFinishTuning`]).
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

    /// Sets what a pose goal's miss does (the session's `on_miss` and
    /// `max_reroute_travel`; by default their defaults).
    pub fn set_miss_rule(&mut self, rule: MissRule) -> Result<(), ControllerError> {
        // The session settings' own range.
        freepush_config::SessionSettings {
            on_miss: rule.on_miss,
            max_reroute_travel: rule.max_reroute_travel,
            ..Default::default()
        }
        .validate()?;
        self.miss = rule;
        Ok(())
    }

    /// What a pose goal's miss does.
    pub fn miss_rule(&self) -> MissRule {
        self.miss
    }

    /// Changes the per-step wall-clock deadline, ms (must be > 0).
    pub fn set_deadline_ms(&mut self, ms: f64) -> Result<(), ControllerError> {
        freepush_model::params::check_positive("mpc.deadline_ms", ms)?;
        self.config.mpc.deadline_ms = ms;
        Ok(())
    }

    /// Forgets the previous plan, the route, the
    /// friction estimate (the box may be another), the commands in flight
    /// and the delay estimate (the robot may be another): the next step
    /// starts cold, with the configured friction and delay.
    pub fn reset(&mut self) {
        self.forget_solution();
        self.goals.forget_route();
        self.observer.reset();
        if self.config.adaptation.enabled {
            self.solve.set_friction_mu(self.config.object.mu);
        }
    }

    /// Forgets what the solver's problem instance had (warm start,
    /// fallback, restarts and progress watch), not the route.
    fn forget_solution(&mut self) {
        self.solve.forget();
        self.stall.reset();
    }

    /// The current friction estimate, when adaptation is on.
    pub fn friction_mu(&self) -> Option<f64> {
        self.observer.friction_mu()
    }

    /// Tells the controller which commands were sent for the last periods
    /// (up to [`crate::config::MAX_DELAY_PERIODS`], oldest first): the
    /// caller's record, when it answered some periods itself, as a stop at
    /// the goal. By default the controller keeps its own.
    pub fn set_in_flight(&mut self, commands: &[Command]) {
        self.observer.set_in_flight(commands);
    }

    /// Periods went by that this controller did not step (its caller
    /// answered them, or dropped their observations): the delay estimate's
    /// record of consecutive periods starts again (the estimate stays).
    pub fn forget_delay_history(&mut self) {
        self.observer.forget_delay_history();
    }

    /// The actuation delay planned for, periods: the estimate, or the
    /// configured `mpc.delay_periods`.
    pub fn delay_periods(&self) -> usize {
        self.observer.delay_periods()
    }
}
