//! The *solve* stage: one Ipopt instance of the OCP and how each step's
//! solve is started and rescued, within the step's budget. The previous
//! solution, shifted by the periods since, is the warm start; a cold step
//! towards a pose goal begins from a template of an earlier cold start
//! ([`crate::template`]) when one is near; when there is no usable plan,
//! solves from rolled-out guesses follow ([`RestartTuning`]); and when
//! every solve fails the previous plan's next step is replayed, then a
//! stop.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use freepush_ipopt::{IterationBudget, Options, Solution, SolveReport, Solver, Start, Status};
use freepush_model::state::ix;
use freepush_model::{Control, State, NU, NX};

use super::output::{Command, CommandSource, Plan, StepOutput};
use super::tuning::{ControllerTuning, RestartTuning};
use super::ControllerError;
use crate::config::Config;
use crate::ocp::{u_index, x_index, PushProblem, Reference, BLOCK};
use crate::template::{Key, Templates};

/// The last accepted plan, replayed when a solve fails.
struct Fallback {
    plan: Plan,
    /// Control steps since it was computed.
    age: usize,
}

/// What one solve is given.
pub(super) struct SolveInput<'a> {
    /// When the step's budget started.
    pub started: Instant,
    /// The state the plan starts from (predicted and clamped).
    pub x0: State,
    /// The terminal goal.
    pub goal: [f64; 3],
    /// The tracking problem's stage references (`None` for a pose goal).
    pub references: Option<&'a [Reference]>,
    /// The pose goal of a pose-goal step (a route's too), which keys its
    /// cold-start templates (a path has none).
    pub pose_goal: Option<[f64; 3]>,
}

pub(super) struct Solve {
    solver: Solver<PushProblem>,
    /// What the next step warm-starts from: the last accepted solution, or
    /// the best iterate of a step whose solves all failed (typically cut by
    /// the deadline), so solver progress carries over between steps.
    warm_source: Option<Solution>,
    fallback: Option<Fallback>,
    warm: Solution,
    guess: Vec<f64>,
    /// Steps answered by [`Solve::skip`] since the warm source was stored:
    /// the warm start must move that many more intervals.
    skipped: usize,
    /// The goal of the last solve.
    goal: Option<[f64; 3]>,
    /// Converged cold starts, the start of later ones towards similar goals;
    /// shared by the controllers of one configuration in a worker.
    templates: Arc<Mutex<Templates>>,
    /// Seeding templates: Ipopt's acceptable cold starts are kept too,
    /// where a session's controller keeps only converged ones.
    pub(super) seeding: bool,
}

impl Solve {
    pub(super) fn new(
        config: &Config,
        options: &Options,
        tuning: &ControllerTuning,
    ) -> Result<Self, ControllerError> {
        let solver = Solver::new(PushProblem::new(config), options)?;
        Ok(Self {
            solver,
            warm_source: None,
            fallback: None,
            warm: Solution::default(),
            guess: vec![0.0; BLOCK * config.mpc.horizon],
            skipped: 0,
            goal: None,
            templates: Arc::new(Mutex::new(Templates::with_tuning(tuning.templates))),
            seeding: false,
        })
    }

    pub(super) fn problem(&self) -> &PushProblem {
        self.solver.problem()
    }

    /// Plans with floor friction `mu` from the next solve on.
    pub(super) fn set_friction_mu(&mut self, mu: f64) {
        self.solver.problem_mut().set_friction_mu(mu);
    }

    /// Makes the problem the pose-goal one or the tracking one (a new
    /// Ipopt instance with friction `mu`, and a cold start, when it
    /// changes); whether it changed.
    pub(super) fn use_problem(
        &mut self,
        tracking: bool,
        config: &Config,
        options: &Options,
        mu: Option<f64>,
    ) -> Result<bool, ControllerError> {
        if self.problem().is_tracking() == tracking {
            return Ok(false);
        }
        let mut problem = if tracking {
            PushProblem::tracking(config)
        } else {
            PushProblem::new(config)
        };
        if let Some(mu) = mu {
            problem.set_friction_mu(mu);
        }
        self.solver = Solver::new(problem, options)?;
        self.forget();
        Ok(true)
    }

    /// Forgets the warm start and the fallback.
    pub(super) fn forget(&mut self) {
        self.warm_source = None;
        self.fallback = None;
        self.skipped = 0;
        self.goal = None;
    }

    pub(super) fn templates(&self) -> MutexGuard<'_, Templates> {
        lock(&self.templates)
    }

    pub(super) fn templates_handle(&self) -> Arc<Mutex<Templates>> {
        self.templates.clone()
    }

    pub(super) fn share_templates(&mut self, templates: Arc<Mutex<Templates>>) {
        self.templates = templates;
    }

    /// Records `goal` as this step's; whether it moved from the last one by
    /// more than `tuning.solve.goal_change` with `reset_on_change` (the
    /// pose goal's rule; a path's reference moves on every step): then
    /// the warm start is dropped and the step starts from fresh guesses.
    pub(super) fn goal_moved(
        &mut self,
        goal: [f64; 3],
        reset_on_change: bool,
        tuning: &ControllerTuning,
    ) -> bool {
        let moved = self.goal.replace(goal).is_some_and(|g| {
            reset_on_change && (g[0] - goal[0]).hypot(g[1] - goal[1]) > tuning.solve.goal_change
        });
        if moved {
            self.warm_source = None;
            self.skipped = 0;
        }
        moved
    }

    /// The step's solves: warm start or template, restarts, fallback. The
    /// output's observation fields (adjustments, stall, friction, path,
    /// delay) are the caller's to fill in.
    pub(super) fn solve(
        &mut self,
        input: SolveInput,
        config: &Config,
        tuning: &ControllerTuning,
    ) -> Result<StepOutput, ControllerError> {
        let SolveInput {
            started,
            x0,
            goal,
            references,
            pose_goal,
        } = input;
        // The solver does not start an iteration that would end past its
        // deadline, but one can take longer than those before it, and the
        // plan and the reply come after the solve: keep a margin of the
        // budget for them, so that the step as a whole stays inside it.
        let budget_ms = config.mpc.deadline_ms;
        let margin_ms = tuning
            .solve
            .margin_ms
            .min(tuning.solve.margin_fraction * budget_ms);
        let deadline = started + Duration::from_secs_f64((budget_ms - margin_ms) / 1e3);
        {
            let p = self.solver.problem_mut();
            p.set_initial_state(x0);
            p.set_goal(goal);
            if let Some(refs) = references {
                p.set_references(refs);
            }
        }
        let restart_tuning = &tuning.restart;
        let mut attempts = Attempts::default();

        // Only a cold start keeps or uses templates.
        let cold = self.warm_source.is_none();
        let tracking = self.problem().is_tracking();
        let key = pose_goal
            .filter(|_| cold)
            .and_then(|g| Key::new(tracking, &x0, g, &tuning.templates));
        let mut templated = false;
        if let Some(source) = &self.warm_source {
            let steps = 1 + std::mem::take(&mut self.skipped);
            shift_solution(self.solver.problem(), source, &mut self.warm, steps);
            let report = self.solver.solve_with_budget(
                Start::Warm(&self.warm),
                Some(deadline),
                budget(config, config.mpc.warm_iterations),
            )?;
            attempts.record(&report, self.solver.solution());
        } else if let Some(key) = &key {
            let horizon = self.problem().horizon();
            let found = lock(&self.templates).start_for(key, horizon, &mut self.warm);
            if found {
                templated = true;
                // A template that turns out a poor start leaves the
                // rollouts time for theirs.
                let share = deadline.saturating_duration_since(started);
                let until = started + share.mul_f64(tuning.solve.template_fraction);
                let report = self.solver.solve_with_budget(
                    Start::Warm(&self.warm),
                    Some(until),
                    budget(config, config.mpc.warm_iterations),
                )?;
                attempts.record(&report, self.solver.solution());
            }
        }
        // Restart from rolled-out guesses when there is no usable warm
        // solution. A usable one that parks the robot short of the goal is
        // kept: restarting from it changed no outcome over seven draws and
        // cost up to 7 % more solves (docs/decisions/rule-families.md).
        let restart = attempts.best.is_none();
        if restart {
            let min_solve = Duration::from_secs_f64(tuning.solve.min_restart_solve_ms / 1e3);
            let mut last_solve = Duration::ZERO;
            for turn in guess_order(&x0, goal, restart_tuning) {
                // A caller that has gone (the worker's cancel flag) stops
                // the step, not only its running solve: each restart would
                // stop at its first iteration, but after its set-up.
                if freepush_ipopt::cancel_requested() {
                    break;
                }
                let left = deadline.saturating_duration_since(Instant::now());
                // Stop at the first plan that moves the box: the guesses are
                // ordered by promise, and every further solve delays the other
                // sessions on this worker. Otherwise start another guess only
                // if a solve like the last one still fits.
                if let Some((_, sol)) = &attempts.best {
                    if !self.is_stuck(&sol.x, restart_tuning)
                        || left < last_solve.mul_f64(tuning.solve.next_solve_factor)
                    {
                        break;
                    }
                }
                if left < min_solve {
                    break;
                }
                self.set_guess(turn, config, restart_tuning);
                let report = self.solver.solve_with_budget(
                    Start::Primal(&self.guess),
                    Some(deadline),
                    budget(config, config.mpc.cold_iterations),
                )?;
                last_solve = report.solve_time;
                attempts.record(&report, self.solver.solution());
            }
        }

        let mut out = StepOutput::stop(attempts.last_status.unwrap_or(Status::Failed));
        out.iterations = attempts.iterations;
        out.solves = attempts.solves;
        out.restarted = restart;
        out.templated = templated;
        out.solve_time = attempts.time;
        // A miss is a step whose command could not come from a fresh plan
        // because the deadline cut its solves.
        out.deadline_missed = attempts.deadline_hit && attempts.best.is_none();
        if let Some((report, solution)) = attempts.best {
            let plan = self.plan_of(&solution.x);
            out.command = first_command(&plan.states[1]);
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
                if !self.is_stuck(&solution.x, restart_tuning) {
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

    /// Answers a step without solving: the previous plan's next step, or a
    /// stop. The next solve shifts the warm start by the skipped steps.
    pub(super) fn skip(&mut self) -> StepOutput {
        let mut out = StepOutput::stop(Status::DeadlineReached);
        out.deadline_missed = true;
        if self.warm_source.is_some() {
            self.skipped += 1;
        }
        self.fall_back(&mut out);
        out
    }

    /// The previous plan's next step, or a stop when it is used up.
    fn fall_back(&mut self, out: &mut StepOutput) {
        if let Some(fb) = &mut self.fallback {
            fb.age += 1;
            if let Some(next) = fb.plan.states.get(fb.age + 1) {
                out.command = first_command(next);
                out.source = CommandSource::PreviousPlan;
                out.plan = fb.plan.clone();
            } else {
                self.fallback = None;
            }
        }
    }

    /// Whether a plan leaves the object nearly where it is although the
    /// goal is not reached (the turn-in-place stationary point).
    fn is_stuck(&self, w: &[f64], tuning: &RestartTuning) -> bool {
        let p = self.problem();
        let model = p.model();
        let goal = p.goal();
        let start = model.object_pose(p.initial_state());
        let end = model.object_pose(&p.state(w, p.horizon()));
        let motion = (end[0] - start[0]).hypot(end[1] - start[1]);
        let distance = (goal[0] - start[0]).hypot(goal[1] - start[1]);
        motion < tuning.stuck_motion && distance > tuning.stuck_distance
    }

    /// A rolled-out guess: accelerate to a fraction of full speed while
    /// turning towards `turn` times that fraction of ω_max.
    fn set_guess(&mut self, turn: f64, config: &Config, tuning: &RestartTuning) {
        let robot = config.robot;
        let dt = config.mpc.dt;
        let fraction = tuning.guess_speed_fraction;
        let policy = move |_k: usize, x: &State| {
            let v_target = robot.v_max * fraction;
            let w_target = turn * robot.omega_max * fraction;
            [(v_target - x[ix::V]) / dt, (w_target - x[ix::OMEGA]) / dt]
        };
        let mut guess = std::mem::take(&mut self.guess);
        self.problem().rollout_into(&mut guess, &policy);
        self.guess = guess;
    }

    fn plan_of(&self, w: &[f64]) -> Plan {
        let p = self.problem();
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

/// The command that reaches the planned state `x`.
fn first_command(x: &State) -> Command {
    Command {
        v: x[ix::V],
        omega: x[ix::OMEGA],
    }
}

/// The iteration budget of a solve of at most `iterations` (none when 0),
/// `mpc.truncate_violation`.
fn budget(config: &Config, iterations: u32) -> Option<IterationBudget> {
    (iterations > 0).then_some(IterationBudget {
        iterations,
        max_violation: config.mpc.truncate_violation,
    })
}

/// Turn directions of the restart guesses, the one towards the goal first,
/// so that a deadline that cuts the round keeps the likeliest.
fn guess_order(x0: &State, goal: [f64; 3], tuning: &RestartTuning) -> [f64; 3] {
    let bearing = freepush_model::contact::wrap_angle(
        (goal[1] - x0[ix::Y]).atan2(goal[0] - x0[ix::X]) - x0[ix::THETA],
    );
    let b = tuning.turn_first_bearing;
    if bearing > b {
        [1.0, 0.0, -1.0]
    } else if bearing < -b {
        [-1.0, 0.0, 1.0]
    } else {
        [0.0, 1.0, -1.0]
    }
}

/// The templates, locked. They are only a start: a panic that left them
/// half-updated leaves nothing that a solve would not repair.
pub(super) fn lock(templates: &Mutex<Templates>) -> MutexGuard<'_, Templates> {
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
        // A tie in objective (to rounding) keeps the earlier solve.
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

    #[test]
    fn the_guess_towards_the_goal_comes_first() {
        let tuning = RestartTuning::default();
        let x0 = [0.0; NX];
        assert_eq!(guess_order(&x0, [1.0, 1.0, 0.0], &tuning), [1.0, 0.0, -1.0]);
        assert_eq!(
            guess_order(&x0, [1.0, -1.0, 0.0], &tuning),
            [-1.0, 0.0, 1.0]
        );
        assert_eq!(guess_order(&x0, [1.0, 0.1, 0.0], &tuning), [0.0, 1.0, -1.0]);
    }

    #[test]
    fn a_shift_moves_every_block_earlier_and_repeats_the_last() {
        let src = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut dst = Vec::new();
        shift_into(&src, &mut dst, 2, 1);
        assert_eq!(dst, [3.0, 4.0, 5.0, 6.0, 5.0, 6.0]);
        dst.clear();
        shift_into(&src, &mut dst, 2, 2);
        assert_eq!(dst, [5.0, 6.0, 5.0, 6.0, 5.0, 6.0]);
    }
}
