//! Safe layer over [`ipopt_sys`] (Ipopt 3.11 with MUMPS, as packaged by Debian) for the freepush
//! MPC: one [`Solver`] owns one Ipopt instance for one fixed-structure NLP and re-solves it many
//! times (10 Hz per robot), cold or warm, under a wall-clock deadline.
//!
//! ```text
//! min f(x)  s.t.  g_l <= g(x) <= g_u,  x_l <= x <= x_u
//! ```
//!
//! * Implement [`Problem`]; create a [`Solver`] once with [`Options`]; call [`Solver::solve`]
//!   each control period with a [`Start`] and an optional deadline (a [`std::time::Instant`]).
//! * Only real failures are `Err` (invalid option, creation failure, a panicking callback,
//!   a start vector of the wrong length, inconsistent bounds). Everything Ipopt itself reports, including
//!   infeasibility, iteration limit and a missed deadline, is [`SolveReport::status`].
//!
//! ```
//! use freepush_ipopt::{Options, Problem, Solver, Start, Status};
//! use std::time::{Duration, Instant};
//!
//! /// min (x - 2)²  s.t.  x² <= 2, so x* = √2.
//! struct Tiny;
//!
//! impl Problem for Tiny {
//!     fn num_variables(&self) -> usize { 1 }
//!     fn num_constraints(&self) -> usize { 1 }
//!     fn variable_bounds(&self, l: &mut [f64], u: &mut [f64]) {
//!         l[0] = f64::NEG_INFINITY;
//!         u[0] = f64::INFINITY;
//!     }
//!     fn constraint_bounds(&self, l: &mut [f64], u: &mut [f64]) {
//!         l[0] = f64::NEG_INFINITY;
//!         u[0] = 2.0;
//!     }
//!     fn initial_point(&self, x: &mut [f64]) { x[0] = 0.0 }
//!     fn objective(&mut self, x: &[f64], _: bool) -> Option<f64> { Some((x[0] - 2.0).powi(2)) }
//!     fn objective_gradient(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
//!         g[0] = 2.0 * (x[0] - 2.0);
//!         true
//!     }
//!     fn constraints(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
//!         g[0] = x[0] * x[0];
//!         true
//!     }
//!     fn jacobian_structure(&self) -> Vec<(usize, usize)> { vec![(0, 0)] }
//!     fn jacobian_values(&mut self, x: &[f64], _: bool, v: &mut [f64]) -> bool {
//!         v[0] = 2.0 * x[0];
//!         true
//!     }
//!     fn hessian_structure(&self) -> Vec<(usize, usize)> { vec![(0, 0)] }
//!     fn hessian_values(
//!         &mut self, _: &[f64], _: bool, obj_factor: f64, lambda: &[f64], _: bool, v: &mut [f64],
//!     ) -> bool {
//!         v[0] = 2.0 * obj_factor + 2.0 * lambda[0];
//!         true
//!     }
//! }
//!
//! let mut solver = Solver::new(Tiny, &Options::default())?;
//! let report = solver.solve(Start::Cold, None)?;
//! assert_eq!(report.status, Status::Converged);
//! assert!((solver.solution().x[0] - 2f64.sqrt()).abs() < 1e-7);
//!
//! // Next control period: warm start from the last solution, with a 50 ms budget.
//! let deadline = Instant::now() + Duration::from_millis(50);
//! let report = solver.solve(Start::WarmFromLast, Some(deadline))?;
//! assert!(report.status.is_success() || report.status == Status::DeadlineReached);
//! # Ok::<(), freepush_ipopt::Error>(())
//! ```
//!
//! # Thread rule: one solve per process at a time
//!
//! MUMPS 5 as used by Ipopt 3.11 is not known to be thread-safe (it keeps Fortran module state),
//! and Ipopt 3.11 itself tags every vector and matrix change from a process-wide non-atomic
//! counter (`TaggedObject::unique_tag_`). Therefore every
//! call into Ipopt (creation, solve, destruction) takes one process-wide lock; a second thread
//! calling [`Solver::solve`] waits until the first solve finishes. A [`Solver`] may be moved to
//! another thread (it is `Send` when the problem is), but solves never run in parallel.
//! **To use several cores, run several processes.**
//!
//! # Warm starts and `ReOptimizeTNLP`
//!
//! ipopt-sys calls `Initialize` + `OptimizeTNLP` on the first solve and `ReOptimizeTNLP` on every
//! later one, so the algorithm objects are built once and reused. Options that select objects
//! (`hessian_approximation`, `mu_strategy`, `linear_solver`) are therefore fixed after the first
//! solve, which is why [`Options`] is only accepted by [`Solver::new`]. Options read when the
//! algorithm is (re)initialised are honoured on every solve: Ipopt 3.11 builds the warm-start
//! initializer unconditionally and re-reads `warm_start_init_point` and `mu_init` at the start of
//! each solve. The solver uses exactly that: before each solve it sets `warm_start_init_point`
//! and `mu_init` according to the [`Start`] (only when they differ from the previous solve).
//! The tests check it at iteration 0 (Ipopt's dual infeasibility there shows which multipliers
//! it started from) and by iteration counts (a cold re-solve after a warm one behaves exactly like
//! the first cold solve). Switching costs two option writes, under 1 µs. (The fallback, a new
//! instance per solve, would have cost ~0.3 ms for `Solver::new` plus ~0.5 ms of first-solve
//! setup at n = 184.)
//!
//! A warm start pays off only with a small initial barrier parameter
//! ([`Options::warm_start_mu_init`]) and a primal-dual point shifted to the new horizon: on a
//! 184-variable point-mass MPC (tests/mpc_like.rs) cold starts took 11.8 iterations on average,
//! primal-only starts 8.4, warm starts from the unshifted previous solution 7.2 and warm starts
//! from the shifted one 3.9 (roughly 1 ms per iteration with MUMPS on a loaded 2-core machine).
//!
//! Bounds, including which variables are fixed (`x_l == x_u`), may change between solves. Ipopt
//! rebuilds its problem structure (and its linear solver's analysis) from them at a solve whose
//! bounds differ from the last completed solve's, and keeps it otherwise
//! (`warm_start_same_structure`, set per solve; see `structure.rs`). The sparsity structure is
//! queried from the [`Problem`] once, in [`Solver::new`], and replayed from a cache.
//!
//! `Initialize` reads an `ipopt.opt` file from the current directory if one exists, which then
//! overrides these options; do not leave one lying around the service's working directory.
//! Ipopt prints its complaint about a rejected option to stdout even at `print_level` 0.
//!
//! # Failures inside a solve
//!
//! Bounds and the cold starting point are taken from the [`Problem`] in Rust before Ipopt starts
//! (and checked), because Ipopt 3.11 mishandles failures of those callbacks in a re-solve. A
//! panic in an evaluation callback is caught, makes every further evaluation fail and stops Ipopt
//! at the next iteration; `solve` then returns [`Error::CallbackPanicked`] and the solver can be
//! used again.

pub mod kkt;
mod options;
mod solver;
mod structure;

pub use options::{
    HessianMode, LinearSolver, MuStrategy, OptionValue, Options, STRUCTURED_PIVOT_TOLERANCE,
};
pub use solver::{cancel_requested, watch_cancel_flag, Solver};

use std::time::Duration;

/// An NLP: min f(x) s.t. g_l <= g(x) <= g_u, x_l <= x <= x_u.
/// Structures are queried once, when the solver is created; sizes never change afterwards.
///
/// Infinite bounds are `f64::INFINITY` / `f64::NEG_INFINITY` (anything beyond ±1e19 counts as
/// infinite). Every slice passed in has exactly the length implied by the sizes and structures;
/// the callbacks must fill all of it.
pub trait Problem {
    fn num_variables(&self) -> usize;
    fn num_constraints(&self) -> usize;
    /// Queried before every solve, so bounds may change between solves (also which variables are
    /// fixed by `lower == upper`). Called once per solve, together with `constraint_bounds`.
    fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]);
    fn constraint_bounds(&self, lower: &mut [f64], upper: &mut [f64]);
    /// Starting point for a cold start. Called at the start of every [`Start::Cold`] solve.
    fn initial_point(&self, x: &mut [f64]);
    /// Each eval returns false (or None) when the point cannot be evaluated (e.g. NaN); Ipopt then backtracks.
    fn objective(&mut self, x: &[f64], new_x: bool) -> Option<f64>;
    fn objective_gradient(&mut self, x: &[f64], new_x: bool, grad: &mut [f64]) -> bool;
    fn constraints(&mut self, x: &[f64], new_x: bool, g: &mut [f64]) -> bool;
    /// (row, col) of each Jacobian non-zero, 0-based. Called once.
    fn jacobian_structure(&self) -> Vec<(usize, usize)>;
    /// Called at most once per point within a solve: when Ipopt asks again at a point with the
    /// same bits, the solver answers with the values it got (a new solve always asks again, so
    /// the Jacobian may depend on data changed between solves).
    fn jacobian_values(&mut self, x: &[f64], new_x: bool, values: &mut [f64]) -> bool;
    /// (row, col) with row >= col (lower triangle) of each Lagrangian Hessian non-zero. Called once.
    /// Not called when the options ask for the limited-memory Hessian.
    fn hessian_structure(&self) -> Vec<(usize, usize)>;
    /// `values` = `obj_factor` * ∇²f(x) + Σ `lambda[i]` ∇²g_i(x), in the order of
    /// [`Problem::hessian_structure`].
    fn hessian_values(
        &mut self,
        x: &[f64],
        new_x: bool,
        obj_factor: f64,
        lambda: &[f64],
        new_lambda: bool,
        values: &mut [f64],
    ) -> bool;
}

/// Initial point of one solve.
#[derive(Clone, Copy, Debug)]
pub enum Start<'a> {
    /// x from [`Problem::initial_point`], multipliers initialised by Ipopt
    /// (`warm_start_init_point no`, `mu_init` = [`Options::mu_init`]).
    Cold,
    /// The given x (length n), multipliers initialised by Ipopt, as for `Cold`.
    Primal(&'a [f64]),
    /// x and all multipliers from the given solution (`warm_start_init_point yes`,
    /// `mu_init` = [`Options::warm_start_mu_init`]). All four vectors must have their full
    /// lengths (n, m, n, n).
    Warm(&'a Solution),
    /// Like `Warm` with this solver's own [`Solver::solution`] (no clone needed). Fails with
    /// [`Error::StartDimension`] if there is no previous solution yet.
    WarmFromLast,
}

/// Primal-dual point: what Ipopt returned, and what a warm start needs. `clone_from` reuses
/// the buffers, so copying into a kept `Solution` of the same sizes does not allocate.
#[derive(Debug, Default)]
pub struct Solution {
    /// Primal variables, length n.
    pub x: Vec<f64>,
    /// Constraint multipliers, length m (Ipopt's sign convention: the Lagrangian is
    /// f + lambdaᵀg).
    pub lambda: Vec<f64>,
    /// Lower bound multipliers, length n (>= 0; 0 where there is no lower bound).
    pub z_lower: Vec<f64>,
    /// Upper bound multipliers, length n (>= 0; 0 where there is no upper bound).
    pub z_upper: Vec<f64>,
}

impl Clone for Solution {
    fn clone(&self) -> Self {
        Self {
            x: self.x.clone(),
            lambda: self.lambda.clone(),
            z_lower: self.z_lower.clone(),
            z_upper: self.z_upper.clone(),
        }
    }

    fn clone_from(&mut self, source: &Self) {
        self.x.clone_from(&source.x);
        self.lambda.clone_from(&source.lambda);
        self.z_lower.clone_from(&source.z_lower);
        self.z_upper.clone_from(&source.z_upper);
    }
}

/// Outcome of a solve, coarse. The raw Ipopt code is in [`SolveReport::ipopt_status`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// `Solve_Succeeded` (0) or `Feasible_Point_Found` (6).
    Converged,
    /// `Solved_To_Acceptable_Level` (1).
    Acceptable,
    /// The deadline passed; the solution is the iterate reached by then.
    DeadlineReached,
    /// `Maximum_Iterations_Exceeded` (-1) or `Maximum_CpuTime_Exceeded` (-4).
    IterationLimit,
    /// Stopped by the solve's [`IterationBudget`]: after its iterations, at an iterate whose
    /// constraint violation was within the budget's. Not converged, but a point the caller
    /// asked to accept.
    Truncated,
    /// `Infeasible_Problem_Detected` (2): converged to a point of local infeasibility.
    Infeasible,
    /// Anything else (restoration failure, tiny steps, invalid numbers, diverging, errors).
    Failed,
}

impl Status {
    /// The snake-case name (`deadline_reached`), as in JSON and on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::Acceptable => "acceptable",
            Status::DeadlineReached => "deadline_reached",
            Status::IterationLimit => "iteration_limit",
            Status::Truncated => "truncated",
            Status::Infeasible => "infeasible",
            Status::Failed => "failed",
        }
    }

    /// Converged or Acceptable.
    pub fn is_success(self) -> bool {
        matches!(self, Status::Converged | Status::Acceptable)
    }

    /// A success, or stopped by an [`IterationBudget`] within its constraint violation: a
    /// point the caller can use.
    pub fn is_usable(self) -> bool {
        self.is_success() || self == Status::Truncated
    }
}

/// When a solve may stop before it converges ([`Solver::solve_with_budget`]): at the first
/// iterate, from iteration `iterations` on, whose constraint violation (Ipopt's `inf_pr`, as
/// in [`SolveReport::constraint_violation`]) is at most `max_violation`. A real-time
/// controller warm-started from its previous plan needs a bounded number of iterations per
/// step more than a converged plan: the next step goes on from where this one stopped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IterationBudget {
    /// Iterations before the solve may stop; at least 1.
    pub iterations: u32,
    /// Largest constraint violation of an iterate the solve may stop at; finite, >= 0.
    pub max_violation: f64,
}

impl IterationBudget {
    /// Checks the fields ([`Error::InvalidBudget`] names the bad one).
    pub fn validate(&self) -> Result<(), Error> {
        if self.iterations == 0 {
            return Err(Error::InvalidBudget(
                "iterations = 0; at least 1 (or no budget)".into(),
            ));
        }
        if !(self.max_violation.is_finite() && self.max_violation >= 0.0) {
            return Err(Error::InvalidBudget(format!(
                "max_violation = {}; finite and >= 0",
                self.max_violation
            )));
        }
        Ok(())
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What one solve did.
#[derive(Clone, Debug)]
pub struct SolveReport {
    pub status: Status,
    /// Raw `ApplicationReturnStatus`.
    pub ipopt_status: i32,
    /// Ipopt iterations (the last `iter` Ipopt reported; 0 if it stopped at the initial point).
    pub iterations: u32,
    /// Final objective value (NaN if Ipopt reported none).
    pub objective: f64,
    /// Last `inf_pr` Ipopt reported (max-norm primal infeasibility, of Ipopt's internally
    /// scaled problem; NaN if no iteration was reported).
    pub constraint_violation: f64,
    /// Last `inf_du` Ipopt reported (scaled; NaN if no iteration was reported).
    pub dual_infeasibility: f64,
    /// Wall-clock time of the solve, including the evaluations it runs before Ipopt starts (the
    /// scaling check of `structure.rs`) and excluding time spent waiting for the process-wide
    /// lock.
    pub solve_time: Duration,
    /// Whether Ipopt delivered a primal-dual point, i.e. [`Solver::solution`] now holds this
    /// solve's final iterate. True for the statuses -3..=6 (including a reached deadline and the
    /// iteration limit); false when Ipopt delivered nothing or only a primal point with zeroed
    /// multipliers (e.g. `Invalid_Number_Detected` at the starting point, internal errors). The
    /// solution then still holds the previous solve's point.
    pub solution_updated: bool,
    /// Whether Ipopt kept the problem structure, the NLP scaling and the linear solver's
    /// analysis of an earlier solve (`warm_start_same_structure`): only when that is exact,
    /// i.e. the bounds are those of the solve that built them and the scaling is the identity
    /// (see `structure.rs`).
    pub structure_reused: bool,
}

/// Real failures. Solver outcomes (infeasible, iteration limit, deadline...) are not errors but
/// [`Status`]es.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Ipopt rejected this option (unknown name, wrong type, value out of range or not one of the
    /// allowed strings), or [`Options::validate`] did.
    #[error("invalid Ipopt option `{name}` = `{value}`")]
    InvalidOption { name: String, value: String },
    /// An [`IterationBudget`] with a bad field.
    #[error("invalid iteration budget: {0}")]
    InvalidBudget(String),
    /// An option the solver manages itself was given in [`Options::extra`].
    #[error(
        "option `{name}` is set by the solver for each solve and cannot be given in Options::extra"
    )]
    ReservedOption { name: String },
    /// Ipopt accepted every option individually but refused the combination when the solve
    /// started (`Invalid_Option`, -12). Ipopt prints the reason at `print_level` >= 1.
    #[error("Ipopt rejected the option set when starting the solve")]
    OptionsRejected,
    /// The problem's sizes or structures are unusable (out-of-range index, upper-triangle Hessian
    /// entry, too large for Ipopt's 32-bit indices, no variables).
    #[error("invalid problem: {0}")]
    InvalidProblem(String),
    /// The bounds returned for this solve are inconsistent (lower > upper, or NaN). Checked
    /// before Ipopt is called.
    #[error("invalid bounds: {0}")]
    InvalidBounds(String),
    /// `cnlp_create_problem` failed.
    #[error("creating the Ipopt problem failed: {0}")]
    Create(String),
    /// A [`Problem`] callback panicked. The panic was caught, Ipopt was stopped, and the solver can
    /// be used again (the problem value itself may be in whatever state the panic left it).
    #[error("a problem callback panicked: {0}")]
    CallbackPanicked(String),
    /// A [`Start`] vector has the wrong length.
    #[error("start vector `{what}` has length {got}, expected {expected}")]
    StartDimension {
        what: &'static str,
        expected: usize,
        got: usize,
    },
}
