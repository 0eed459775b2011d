//! The [`Solver`]: owns one cnlp (Ipopt) instance and the callback trampolines.

use std::ffi::{c_void, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::ptr;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use ipopt_sys as sys;

use crate::options::OptionValue;
use crate::structure::{self, SameStructure, ScalingPolicy};
use crate::{Error, IterationBudget, Options, Problem, Solution, SolveReport, Start, Status};

/// Serialises every use of Ipopt in the process (see the crate docs for why).
static IPOPT_LOCK: Mutex<()> = Mutex::new(());

thread_local! {
    /// The cancel flag of the solves this thread runs ([`watch_cancel_flag`]).
    static CANCEL: std::cell::RefCell<Option<std::sync::Arc<std::sync::atomic::AtomicBool>>> =
        const { std::cell::RefCell::new(None) };
}

/// Solves run by the calling thread from now on stop at their next iteration once `flag` is
/// set (from any thread), as if their deadline had come: [`Status::DeadlineReached`] with the
/// last iterate. A solve started while it is set stops at its first iteration. `None` stops
/// watching. This is how a caller that has gone (a cancelled request) frees the solver.
pub fn watch_cancel_flag(flag: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>) {
    CANCEL.with(|c| *c.borrow_mut() = flag);
}

/// Whether the flag this thread watches ([`watch_cancel_flag`]) is set: the caller of the
/// solves has gone, so a step made of several solves starts no more of them.
pub fn cancel_requested() -> bool {
    CANCEL.with(|c| {
        c.borrow()
            .as_ref()
            .is_some_and(|f| f.load(std::sync::atomic::Ordering::Relaxed))
    })
}

fn ipopt_lock() -> MutexGuard<'static, ()> {
    // A poisoned lock only means a thread panicked while holding it; the guarded data is `()`.
    IPOPT_LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// What the init callback hands to Ipopt.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum StartMode {
    /// `Callbacks::start_x` (filled from `Problem::initial_point` or `Start::Primal`).
    Primal,
    /// `Callbacks::start_*`, multipliers included.
    Warm,
    /// Fill everything with NaN: used once to pre-size cnlp's solution buffers with a marker.
    Sentinel,
}

/// Per-iteration data from the intermediate callback.
#[derive(Clone, Copy, Debug)]
struct Progress {
    iterations: u32,
    objective: f64,
    inf_pr: f64,
    inf_du: f64,
}

impl Progress {
    const NONE: Progress = Progress {
        iterations: 0,
        objective: f64::NAN,
        inf_pr: f64::NAN,
        inf_du: f64::NAN,
    };
}

/// Everything the C callbacks need; a pointer to it is cnlp's user data.
struct Callbacks<P> {
    problem: P,
    n: usize,
    m: usize,
    jac_rows: Vec<i32>,
    jac_cols: Vec<i32>,
    /// Empty in limited-memory mode.
    hess_rows: Vec<i32>,
    hess_cols: Vec<i32>,
    exact_hessian: bool,
    start_mode: StartMode,
    start_x: Vec<f64>,
    start_lambda: Vec<f64>,
    start_z_lower: Vec<f64>,
    start_z_upper: Vec<f64>,
    /// This solve's bounds, fetched from the problem before Ipopt starts.
    x_lower: Vec<f64>,
    x_upper: Vec<f64>,
    g_lower: Vec<f64>,
    g_upper: Vec<f64>,
    deadline: Option<Instant>,
    deadline_hit: bool,
    budget: Option<IterationBudget>,
    budget_hit: bool,
    /// When the intermediate callback last ran in this solve, and the
    /// longest time between two of its calls (one iteration).
    last_iteration: Option<Instant>,
    longest_iteration: Duration,
    /// Set by the first panicking callback; from then on the evaluation callbacks fail without
    /// calling the problem, and the intermediate callback stops Ipopt.
    panic: Option<String>,
    progress: Progress,
    /// The constraint Jacobian at the last point it was evaluated in this solve: Ipopt asks
    /// for it more than once at the same point (its gradient-based scaling, then the first
    /// iterate), and that evaluation is one of the costliest of a step.
    jac_memo: JacobianMemo,
    /// The starting point as Ipopt evaluates it for its scaling (fixed variables at their
    /// bound) and the objective gradient there ([`Solver::scaling_is_identity`]).
    scaling_x: Vec<f64>,
    scaling_grad: Vec<f64>,
}

/// The last Jacobian a solve evaluated, and where; `valid` is cleared when a solve starts,
/// since the problem's data (its initial state, goal, references) may have changed since.
#[derive(Default)]
struct JacobianMemo {
    valid: bool,
    x: Vec<f64>,
    values: Vec<f64>,
}

impl JacobianMemo {
    /// The memoised values if they were evaluated at exactly `x` in this solve.
    fn lookup(&self, x: &[f64]) -> Option<&[f64]> {
        let same = self.valid
            && self.x.len() == x.len()
            && self
                .x
                .iter()
                .zip(x)
                .all(|(a, b)| a.to_bits() == b.to_bits());
        same.then_some(self.values.as_slice())
    }

    /// Evaluates the problem's Jacobian at `x` into the memo; false (and no memo) when the
    /// problem cannot.
    fn evaluate<P: Problem>(&mut self, problem: &mut P, x: &[f64], nnz: usize) -> bool {
        self.valid = false;
        self.values.resize(nnz, 0.0);
        if !problem.jacobian_values(x, true, &mut self.values) {
            return false;
        }
        self.x.clear();
        self.x.extend_from_slice(x);
        self.valid = true;
        true
    }

    fn store(&mut self, x: &[f64], values: &[f64]) {
        self.x.clear();
        self.x.extend_from_slice(x);
        self.values.clear();
        self.values.extend_from_slice(values);
        self.valid = true;
    }
}

/// One Ipopt instance solving one [`Problem`] repeatedly. See the crate docs for the thread rule.
pub struct Solver<P: Problem> {
    raw: sys::CNLP_ProblemPtr,
    cb: Callbacks<P>,
    solution: Solution,
    /// `warm_start_init_point` currently set in Ipopt (`None`: not set yet).
    warm_mode_set: Option<bool>,
    /// Whether the coming solve may keep Ipopt's structure, and what is set in Ipopt now.
    same_structure: SameStructure,
    same_structure_set: Option<bool>,
    scaling_policy: ScalingPolicy,
    key_same_structure: CString,
    mu_init_cold: f64,
    mu_init_warm: f64,
    key_warm_start: CString,
    key_mu_init: CString,
    yes: CString,
    no: CString,
}

// SAFETY: the cnlp instance is only touched through `&mut self` (or in `Drop`) while holding the
// process-wide lock, and Ipopt keeps no thread-local state, so moving it between threads is fine.
unsafe impl<P: Problem + Send> Send for Solver<P> {}

fn to_i32(what: &str, v: usize) -> Result<i32, Error> {
    i32::try_from(v).map_err(|_| Error::InvalidProblem(format!("{what} = {v} exceeds i32::MAX")))
}

fn split_structure(
    what: &str,
    entries: Vec<(usize, usize)>,
    rows: usize,
    cols: usize,
    lower_triangle: bool,
) -> Result<(Vec<i32>, Vec<i32>), Error> {
    to_i32(what, entries.len())?;
    let mut r = Vec::with_capacity(entries.len());
    let mut c = Vec::with_capacity(entries.len());
    for (k, (i, j)) in entries.into_iter().enumerate() {
        if i >= rows || j >= cols {
            return Err(Error::InvalidProblem(format!(
                "{what} entry {k} = ({i}, {j}) is outside {rows}x{cols}"
            )));
        }
        if lower_triangle && i < j {
            return Err(Error::InvalidProblem(format!(
                "{what} entry {k} = ({i}, {j}) is above the diagonal; give the lower triangle only"
            )));
        }
        // In range of i32 because rows and cols were checked with to_i32.
        r.push(i as i32);
        c.push(j as i32);
    }
    Ok((r, c))
}

impl<P: Problem> Solver<P> {
    /// Creates the Ipopt instance, sets the options and queries the sizes and structures once.
    pub fn new(problem: P, options: &Options) -> Result<Self, Error> {
        options.validate()?;
        let n = problem.num_variables();
        let m = problem.num_constraints();
        if n == 0 {
            return Err(Error::InvalidProblem("the problem has no variables".into()));
        }
        to_i32("num_variables", n)?;
        to_i32("num_constraints", m)?;
        let (jac_rows, jac_cols) = split_structure(
            "jacobian_structure",
            problem.jacobian_structure(),
            m,
            n,
            false,
        )?;
        let exact_hessian = options.hessian == crate::HessianMode::Exact;
        let (hess_rows, hess_cols) = if exact_hessian {
            split_structure("hessian_structure", problem.hessian_structure(), n, n, true)?
        } else {
            (Vec::new(), Vec::new())
        };

        let cb = Callbacks {
            problem,
            n,
            m,
            jac_rows,
            jac_cols,
            hess_rows,
            hess_cols,
            exact_hessian,
            start_mode: StartMode::Primal,
            start_x: vec![0.0; n],
            start_lambda: vec![0.0; m],
            start_z_lower: vec![0.0; n],
            start_z_upper: vec![0.0; n],
            x_lower: vec![f64::NEG_INFINITY; n],
            x_upper: vec![f64::INFINITY; n],
            g_lower: vec![f64::NEG_INFINITY; m],
            g_upper: vec![f64::INFINITY; m],
            deadline: None,
            deadline_hit: false,
            budget: None,
            budget_hit: false,
            last_iteration: None,
            longest_iteration: Duration::ZERO,
            panic: None,
            progress: Progress::NONE,
            jac_memo: JacobianMemo::default(),
            scaling_x: vec![0.0; n],
            scaling_grad: vec![0.0; n],
        };

        let _lock = ipopt_lock();
        if options.linear_solver == crate::LinearSolver::Structured {
            // Before any solve that could read Ipopt's MA27 pointers, under the lock.
            crate::kkt::register();
        }
        let mut raw: sys::CNLP_ProblemPtr = ptr::null_mut();
        // SAFETY: all callbacks are valid `extern "C"` functions for this `P`.
        let status = unsafe {
            sys::cnlp_create_problem(
                &mut raw,
                0,
                Some(sizes_cb::<P>),
                Some(init_cb::<P>),
                Some(bounds_cb::<P>),
                Some(eval_f_cb::<P>),
                Some(eval_g_cb::<P>),
                Some(eval_grad_f_cb::<P>),
                Some(eval_jac_g_cb::<P>),
                Some(eval_h_cb::<P>),
                None,
            )
        };
        if status != sys::CNLP_CreateProblemStatus_CNLP_SUCCESS || raw.is_null() {
            return Err(Error::Create(format!(
                "cnlp_create_problem returned status {status}"
            )));
        }
        let key = |s: &str| CString::new(s).expect("static option name");
        let mut solver = Solver {
            raw,
            cb,
            solution: Solution {
                x: Vec::with_capacity(n),
                lambda: Vec::with_capacity(m),
                z_lower: Vec::with_capacity(n),
                z_upper: Vec::with_capacity(n),
            },
            warm_mode_set: None,
            same_structure: SameStructure::default(),
            same_structure_set: None,
            scaling_policy: ScalingPolicy::of(&options.extra),
            key_same_structure: key("warm_start_same_structure"),
            mu_init_cold: options.mu_init,
            mu_init_warm: options.warm_start_mu_init,
            key_warm_start: key("warm_start_init_point"),
            key_mu_init: key("mu_init"),
            yes: key("yes"),
            no: key("no"),
        };
        // From here on `Drop` frees `raw` (it takes the lock itself, so release ours first on
        // the error paths below: the lock is not reentrant).
        let result = (|| {
            for (name, value) in options.to_ipopt() {
                solver.set_option(&name, &value)?;
            }
            // SAFETY: `raw` is valid.
            unsafe { sys::cnlp_set_intermediate_callback(solver.raw, Some(intermediate_cb::<P>)) };
            // Size cnlp's solution buffers now and fill them with NaN so that `solve` can tell
            // whether Ipopt's finalize_solution ran (it is not exposed as a callback).
            solver.cb.start_mode = StartMode::Sentinel;
            let ud = solver.user_data();
            // SAFETY: `raw` is valid and `ud` points to `solver.cb`, alive for the call.
            let ok = unsafe { sys::cnlp_init_solution(solver.raw, ud) };
            solver.cb.start_mode = StartMode::Primal;
            if ok == 0 {
                return Err(Error::Create("cnlp_init_solution failed".into()));
            }
            Ok(())
        })();
        drop(_lock);
        result.map(|()| solver)
    }

    pub fn problem(&self) -> &P {
        &self.cb.problem
    }

    pub fn problem_mut(&mut self) -> &mut P {
        &mut self.cb.problem
    }

    /// The last solve's primal and dual solution (x, lambda for g, z_L, z_U), usable as a warm
    /// start. Empty vectors before the first solve that delivered a point; see
    /// [`SolveReport::solution_updated`].
    pub fn solution(&self) -> &Solution {
        &self.solution
    }

    /// Number of variables n.
    pub fn num_variables(&self) -> usize {
        self.cb.n
    }

    /// Number of constraints m.
    pub fn num_constraints(&self) -> usize {
        self.cb.m
    }

    fn user_data(&mut self) -> sys::CNLP_UserDataPtr {
        &mut self.cb as *mut Callbacks<P> as *mut c_void
    }

    /// Passes one option to Ipopt. Must be called with the lock held (or before the instance is
    /// shared, as in `new`).
    fn set_option(&mut self, name: &str, value: &OptionValue) -> Result<(), Error> {
        let invalid = || Error::InvalidOption {
            name: name.to_owned(),
            value: value.to_string(),
        };
        let key = CString::new(name).map_err(|_| invalid())?;
        // SAFETY: `raw` is valid; the strings are NUL-terminated and outlive the call.
        let ok = unsafe {
            match value {
                OptionValue::Str(s) => {
                    let v = CString::new(s.as_str()).map_err(|_| invalid())?;
                    sys::cnlp_add_str_option(self.raw, key.as_ptr(), v.as_ptr())
                }
                OptionValue::Int(i) => sys::cnlp_add_int_option(self.raw, key.as_ptr(), *i),
                OptionValue::Num(x) => sys::cnlp_add_num_option(self.raw, key.as_ptr(), *x),
            }
        };
        if ok == 0 {
            Err(invalid())
        } else {
            Ok(())
        }
    }

    /// Sets `warm_start_init_point` and `mu_init` for the coming solve, if they changed.
    /// Uses pre-built C strings, so it does not allocate on the Rust side.
    fn set_start_mode_options(&mut self, warm: bool) -> Result<(), Error> {
        if self.warm_mode_set == Some(warm) {
            return Ok(());
        }
        let (flag, mu) = if warm {
            (&self.yes, self.mu_init_warm)
        } else {
            (&self.no, self.mu_init_cold)
        };
        // SAFETY: `raw` is valid; the strings are NUL-terminated and owned by `self`.
        let ok = unsafe {
            sys::cnlp_add_str_option(self.raw, self.key_warm_start.as_ptr(), flag.as_ptr()) != 0
                && sys::cnlp_add_num_option(self.raw, self.key_mu_init.as_ptr(), mu) != 0
        };
        if !ok {
            self.warm_mode_set = None;
            return Err(Error::InvalidOption {
                name: "warm_start_init_point/mu_init".into(),
                value: format!("{warm}/{mu:e}"),
            });
        }
        self.warm_mode_set = Some(warm);
        Ok(())
    }

    /// Whether Ipopt's NLP scaling is the identity for the coming solve (`structure.rs`): for
    /// the gradient-based scaling, evaluates the objective gradient and the Jacobian at the
    /// starting point as Ipopt will, the Jacobian into the memo, where Ipopt's own evaluation
    /// at that point finds it. Also clears the memo of the last solve.
    fn scaling_is_identity(&mut self) -> Result<bool, Error> {
        let cb = &mut self.cb;
        cb.jac_memo.valid = false;
        match self.scaling_policy {
            ScalingPolicy::None => return Ok(true),
            ScalingPolicy::Other => return Ok(false),
            ScalingPolicy::GradientBased => {}
        }
        // Ipopt removes a fixed variable and evaluates at its bound.
        for (i, x) in cb.scaling_x.iter_mut().enumerate() {
            let fixed = cb.x_lower[i] == cb.x_upper[i];
            *x = if fixed { cb.x_lower[i] } else { cb.start_x[i] };
        }
        let nnz = cb.jac_rows.len();
        let Callbacks {
            problem,
            scaling_x,
            scaling_grad,
            jac_memo,
            ..
        } = cb;
        let mut identity = false;
        catch_user(|| {
            identity = problem.objective_gradient(scaling_x, true, scaling_grad)
                && jac_memo.evaluate(problem, scaling_x, nnz)
                && structure::identity_at(scaling_grad, &jac_memo.values);
        })?;
        Ok(identity)
    }

    /// Sets `warm_start_same_structure` for the coming solve, if it changed: `yes` only when
    /// [`SameStructure::reusable`]. Returns whether it is `yes`.
    fn set_same_structure_option(&mut self, identity: bool) -> Result<bool, Error> {
        let cb = &self.cb;
        let reuse = self.same_structure.reusable(
            [&cb.x_lower, &cb.x_upper, &cb.g_lower, &cb.g_upper],
            identity,
        );
        if self.same_structure_set == Some(reuse) {
            return Ok(reuse);
        }
        let flag = if reuse { &self.yes } else { &self.no };
        // SAFETY: `raw` is valid; the strings are NUL-terminated and owned by `self`.
        let ok = unsafe {
            sys::cnlp_add_str_option(self.raw, self.key_same_structure.as_ptr(), flag.as_ptr())
        };
        if ok == 0 {
            self.same_structure_set = None;
            return Err(Error::InvalidOption {
                name: "warm_start_same_structure".into(),
                value: reuse.to_string(),
            });
        }
        self.same_structure_set = Some(reuse);
        Ok(reuse)
    }

    /// Copies the start into the pre-allocated buffers the init callback reads.
    fn prepare_start(&mut self, start: Start<'_>) -> Result<StartMode, Error> {
        fn check(what: &'static str, v: &[f64], expected: usize) -> Result<(), Error> {
            if v.len() == expected {
                Ok(())
            } else {
                Err(Error::StartDimension {
                    what,
                    expected,
                    got: v.len(),
                })
            }
        }
        let (n, m) = (self.cb.n, self.cb.m);
        let warm_from = |cb: &mut Callbacks<P>, s: &Solution| -> Result<(), Error> {
            check("x", &s.x, n)?;
            check("lambda", &s.lambda, m)?;
            check("z_lower", &s.z_lower, n)?;
            check("z_upper", &s.z_upper, n)?;
            cb.start_x.copy_from_slice(&s.x);
            cb.start_lambda.copy_from_slice(&s.lambda);
            cb.start_z_lower.copy_from_slice(&s.z_lower);
            cb.start_z_upper.copy_from_slice(&s.z_upper);
            Ok(())
        };
        Ok(match start {
            Start::Cold => {
                let cb = &mut self.cb;
                cb.start_x.fill(0.0);
                catch_user(|| cb.problem.initial_point(&mut cb.start_x))?;
                StartMode::Primal
            }
            Start::Primal(x) => {
                check("x", x, n)?;
                self.cb.start_x.copy_from_slice(x);
                StartMode::Primal
            }
            Start::Warm(s) => {
                warm_from(&mut self.cb, s)?;
                StartMode::Warm
            }
            Start::WarmFromLast => {
                warm_from(&mut self.cb, &self.solution)?;
                StartMode::Warm
            }
        })
    }

    /// Gets this solve's bounds from the problem and checks them.
    ///
    /// Doing this in Rust rather than from Ipopt's get_bounds_info matters: in a re-solve, Ipopt
    /// 3.11 reacts to a failure before the first iterate exists (a false return from the bounds
    /// or starting-point callback, or inconsistent bounds) by calling finalize_solution with the
    /// previous solve's iterate, which crashes when the problem's bound structure changed in
    /// between. So the bounds and starting-point callbacks only replay data checked here and
    /// cannot fail.
    fn fetch_bounds(&mut self) -> Result<(), Error> {
        let cb = &mut self.cb;
        cb.x_lower.fill(f64::NEG_INFINITY);
        cb.x_upper.fill(f64::INFINITY);
        cb.g_lower.fill(f64::NEG_INFINITY);
        cb.g_upper.fill(f64::INFINITY);
        catch_user(|| {
            cb.problem.variable_bounds(&mut cb.x_lower, &mut cb.x_upper);
            cb.problem
                .constraint_bounds(&mut cb.g_lower, &mut cb.g_upper);
        })?;
        for (what, lower, upper) in [
            ("variable", &cb.x_lower, &cb.x_upper),
            ("constraint", &cb.g_lower, &cb.g_upper),
        ] {
            for (i, (l, u)) in lower.iter().zip(upper).enumerate() {
                if l > u || l.is_nan() || u.is_nan() {
                    return Err(Error::InvalidBounds(format!(
                        "{what} {i}: lower {l} > upper {u}"
                    )));
                }
            }
        }
        Ok(())
    }

    /// One solve. `start` chooses the initial point; `deadline` is a wall-clock instant after
    /// which the intermediate callback returns false (Ipopt 3.11 has no max_wall_time, and
    /// max_cpu_time counts the whole process's CPU time cumulatively, so it is useless here).
    ///
    /// The deadline is checked once per Ipopt iteration (after the iteration's function
    /// evaluations and linear solve): the solve stops as soon as the next iteration, taking
    /// as long as the longest one so far, would end after it, so it overruns the deadline
    /// only by an iteration longer than all before it. A deadline already in the past stops
    /// at the initial point (0 iterations).
    ///
    /// Blocks while another solve runs anywhere in the process.
    pub fn solve(
        &mut self,
        start: Start<'_>,
        deadline: Option<Instant>,
    ) -> Result<SolveReport, Error> {
        self.solve_with_budget(start, deadline, None)
    }

    /// [`Solver::solve`], stopping early with [`Status::Truncated`] as `budget` allows (none:
    /// as `solve`). The deadline comes first: an iterate past it ends the solve as
    /// [`Status::DeadlineReached`] whatever its violation.
    pub fn solve_with_budget(
        &mut self,
        start: Start<'_>,
        deadline: Option<Instant>,
        budget: Option<IterationBudget>,
    ) -> Result<SolveReport, Error> {
        if let Some(b) = &budget {
            b.validate()?;
        }
        let mode = self.prepare_start(start)?;
        self.fetch_bounds()?;
        // Part of the solve's time: the Jacobian it evaluates is the one Ipopt's first
        // evaluation takes from the memo.
        let scaling_started = Instant::now();
        let identity = self.scaling_is_identity()?;
        let scaling_time = scaling_started.elapsed();
        let _lock = ipopt_lock();
        let t0 = Instant::now();
        self.set_start_mode_options(mode == StartMode::Warm)?;
        let reused = self.set_same_structure_option(identity)?;

        self.cb.start_mode = mode;
        self.cb.deadline = deadline;
        self.cb.deadline_hit = false;
        self.cb.budget = budget;
        self.cb.budget_hit = false;
        self.cb.last_iteration = None;
        self.cb.longest_iteration = Duration::ZERO;
        self.cb.panic = None;
        self.cb.progress = Progress::NONE;

        // SAFETY: `raw` is valid; cnlp's buffers have length n since `new` (cnlp_init_solution).
        unsafe {
            let data = sys::cnlp_get_solver_data(self.raw);
            *data.x = f64::NAN;
        }
        let ud = self.user_data();
        // SAFETY: `raw` is valid; `ud` points to `self.cb`, which is not touched from Rust
        // until `cnlp_solve` returns.
        let result = unsafe { sys::cnlp_solve(self.raw, ud) };
        let solve_time = t0.elapsed() + scaling_time;
        drop(_lock);

        let cb = &self.cb;
        self.same_structure.after_solve(
            [&cb.x_lower, &cb.x_upper, &cb.g_lower, &cb.g_upper],
            identity,
            reused,
            cb.progress.iterations,
            // A callback's panic leaves no status worth trusting.
            if cb.panic.is_some() {
                i32::MIN
            } else {
                result.status
            },
        );
        if let Some(msg) = self.cb.panic.take() {
            return Err(Error::CallbackPanicked(msg));
        }
        let raw_status: i32 = result.status;
        if raw_status == sys::CNLP_ApplicationReturnStatus_CNLP_INVALID_OPTION {
            return Err(Error::OptionsRejected);
        }

        let (n, m) = (self.cb.n, self.cb.m);
        // finalize_solution ran iff the NaN marker was overwritten. For the statuses not listed
        // here Ipopt finalizes with zero multipliers and objective (its "no result" branch), so
        // that point is not worth keeping as a warm start either.
        // SAFETY: cnlp's buffers have lengths n and m and stay valid until the next solve.
        let finalized = !unsafe { *result.data.x }.is_nan();
        let solution_updated = finalized && matches!(raw_status, -3..=6);
        if solution_updated {
            unsafe {
                fill(&mut self.solution.x, result.data.x, n);
                fill(&mut self.solution.lambda, result.data.mult_g, m);
                fill(&mut self.solution.z_lower, result.data.mult_x_L, n);
                fill(&mut self.solution.z_upper, result.data.mult_x_U, n);
            }
        }
        let progress = self.cb.progress;
        Ok(SolveReport {
            status: classify(raw_status, self.cb.deadline_hit, self.cb.budget_hit),
            ipopt_status: raw_status,
            iterations: progress.iterations,
            objective: if solution_updated {
                result.obj_val
            } else {
                progress.objective
            },
            constraint_violation: progress.inf_pr,
            dual_infeasibility: progress.inf_du,
            solve_time,
            solution_updated,
            structure_reused: reused,
        })
    }
}

impl<P: Problem> Drop for Solver<P> {
    fn drop(&mut self) {
        let _lock = ipopt_lock();
        // SAFETY: `raw` came from cnlp_create_problem and is freed exactly once.
        unsafe { sys::cnlp_free_problem(self.raw) };
    }
}

/// Replaces `dst` by the `len` values at `src` (no allocation once `dst` has the capacity).
unsafe fn fill(dst: &mut Vec<f64>, src: *const f64, len: usize) {
    dst.clear();
    if len > 0 {
        dst.extend_from_slice(std::slice::from_raw_parts(src, len));
    }
}

fn classify(raw: i32, deadline_hit: bool, budget_hit: bool) -> Status {
    match raw {
        0 | 6 => Status::Converged,
        1 => Status::Acceptable,
        2 => Status::Infeasible,
        5 if deadline_hit => Status::DeadlineReached,
        5 if budget_hit => Status::Truncated,
        -1 | -4 => Status::IterationLimit,
        _ => Status::Failed,
    }
}

// ---------------------------------------------------------------------------------------------
// C callbacks. The evaluation and intermediate callbacks run problem code through `guarded`,
// which catches panics (unwinding into C++ would abort the process) and refuses to run once a
// callback of this solve has panicked. The sizes, starting-point and bounds callbacks only replay
// data prepared in Rust.

fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic with a non-string payload".to_owned()
    }
}

/// Runs problem code outside Ipopt, turning a panic into `Error::CallbackPanicked`.
fn catch_user(f: impl FnOnce()) -> Result<(), Error> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|p| Error::CallbackPanicked(panic_message(p)))
}

/// # Safety
/// `ud` must be the `Callbacks<P>` pointer passed to cnlp, with no other live reference to it.
unsafe fn guarded<P: Problem>(
    ud: sys::CNLP_UserDataPtr,
    f: impl FnOnce(&mut Callbacks<P>) -> bool,
) -> sys::CNLP_Bool {
    let cb = &mut *(ud as *mut Callbacks<P>);
    if cb.panic.is_some() {
        return 0;
    }
    match catch_unwind(AssertUnwindSafe(|| f(&mut *cb))) {
        Ok(ok) => sys::CNLP_Bool::from(ok),
        Err(payload) => {
            cb.panic = Some(panic_message(payload));
            0
        }
    }
}

/// A slice from a C pointer; tolerates null for empty vectors.
unsafe fn slice<'a>(p: *const f64, len: usize) -> &'a [f64] {
    if len == 0 || p.is_null() {
        &[]
    } else {
        std::slice::from_raw_parts(p, len)
    }
}

unsafe fn slice_mut<'a>(p: *mut f64, len: usize) -> &'a mut [f64] {
    if len == 0 || p.is_null() {
        &mut []
    } else {
        std::slice::from_raw_parts_mut(p, len)
    }
}

unsafe extern "C" fn sizes_cb<P: Problem>(
    n: *mut sys::CNLP_Index,
    m: *mut sys::CNLP_Index,
    nnz_jac_g: *mut sys::CNLP_Index,
    nnz_h_lag: *mut sys::CNLP_Index,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    // Must not fail: Ipopt 3.11 does not check this callback's result. All sizes were checked
    // to fit in i32 in `Solver::new`.
    let cb = &*(ud as *const Callbacks<P>);
    *n = cb.n as i32;
    *m = cb.m as i32;
    *nnz_jac_g = cb.jac_rows.len() as i32;
    *nnz_h_lag = cb.hess_rows.len() as i32;
    1
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn init_cb<P: Problem>(
    n: sys::CNLP_Index,
    init_x: sys::CNLP_Bool,
    x: *mut sys::CNLP_Number,
    init_z: sys::CNLP_Bool,
    z_l: *mut sys::CNLP_Number,
    z_u: *mut sys::CNLP_Number,
    m: sys::CNLP_Index,
    init_lambda: sys::CNLP_Bool,
    lambda: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    // Replays the start prepared in `Solver::solve`; must not fail (see `fetch_bounds`), so no
    // problem code runs here.
    let cb = &*(ud as *const Callbacks<P>);
    let (n, m) = (n as usize, m as usize);
    if n != cb.n || m != cb.m {
        return 0;
    }
    let sentinel = cb.start_mode == StartMode::Sentinel;
    // Ipopt asks for multipliers only with warm_start_init_point yes, i.e. in Warm mode; the
    // zeros for the other modes are only a defensive default.
    let warm = cb.start_mode == StartMode::Warm;
    let put = |dst: *mut f64, src: &[f64], len: usize| {
        let dst = slice_mut(dst, len);
        if sentinel {
            dst.fill(f64::NAN);
        } else if src.len() == len {
            dst.copy_from_slice(src);
        } else {
            dst.fill(0.0);
        }
    };
    if init_x != 0 {
        put(x, &cb.start_x, n);
    }
    if init_z != 0 {
        put(z_l, if warm { &cb.start_z_lower } else { &[] }, n);
        put(z_u, if warm { &cb.start_z_upper } else { &[] }, n);
    }
    if init_lambda != 0 {
        put(lambda, if warm { &cb.start_lambda } else { &[] }, m);
    }
    1
}

unsafe extern "C" fn bounds_cb<P: Problem>(
    n: sys::CNLP_Index,
    x_l: *mut sys::CNLP_Number,
    x_u: *mut sys::CNLP_Number,
    m: sys::CNLP_Index,
    g_l: *mut sys::CNLP_Number,
    g_u: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    // Replays the bounds checked in `Solver::fetch_bounds`; must not fail (see there).
    let cb = &*(ud as *const Callbacks<P>);
    let (n, m) = (n as usize, m as usize);
    if n == cb.n && m == cb.m {
        slice_mut(x_l, n).copy_from_slice(&cb.x_lower);
        slice_mut(x_u, n).copy_from_slice(&cb.x_upper);
        slice_mut(g_l, m).copy_from_slice(&cb.g_lower);
        slice_mut(g_u, m).copy_from_slice(&cb.g_upper);
    }
    1
}

unsafe extern "C" fn eval_f_cb<P: Problem>(
    n: sys::CNLP_Index,
    x: *const sys::CNLP_Number,
    new_x: sys::CNLP_Bool,
    obj_value: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    guarded::<P>(ud, |cb| {
        match cb.problem.objective(slice(x, n as usize), new_x != 0) {
            Some(f) => {
                *obj_value = f;
                true
            }
            None => false,
        }
    })
}

unsafe extern "C" fn eval_grad_f_cb<P: Problem>(
    n: sys::CNLP_Index,
    x: *const sys::CNLP_Number,
    new_x: sys::CNLP_Bool,
    grad_f: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    guarded::<P>(ud, |cb| {
        let n = n as usize;
        cb.problem
            .objective_gradient(slice(x, n), new_x != 0, slice_mut(grad_f, n))
    })
}

unsafe extern "C" fn eval_g_cb<P: Problem>(
    n: sys::CNLP_Index,
    x: *const sys::CNLP_Number,
    new_x: sys::CNLP_Bool,
    m: sys::CNLP_Index,
    g: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    guarded::<P>(ud, |cb| {
        cb.problem
            .constraints(slice(x, n as usize), new_x != 0, slice_mut(g, m as usize))
    })
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn eval_jac_g_cb<P: Problem>(
    n: sys::CNLP_Index,
    x: *const sys::CNLP_Number,
    new_x: sys::CNLP_Bool,
    _m: sys::CNLP_Index,
    nele_jac: sys::CNLP_Index,
    i_row: *mut sys::CNLP_Index,
    j_col: *mut sys::CNLP_Index,
    values: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    guarded::<P>(ud, |cb| {
        let nnz = nele_jac as usize;
        if nnz != cb.jac_rows.len() {
            return false;
        }
        if values.is_null() {
            if nnz > 0 {
                std::slice::from_raw_parts_mut(i_row, nnz).copy_from_slice(&cb.jac_rows);
                std::slice::from_raw_parts_mut(j_col, nnz).copy_from_slice(&cb.jac_cols);
            }
            true
        } else {
            let (x, values) = (slice(x, n as usize), slice_mut(values, nnz));
            if let Some(memo) = cb.jac_memo.lookup(x) {
                values.copy_from_slice(memo);
                return true;
            }
            let ok = cb.problem.jacobian_values(x, new_x != 0, values);
            if ok {
                cb.jac_memo.store(x, values);
            } else {
                cb.jac_memo.valid = false;
            }
            ok
        }
    })
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn eval_h_cb<P: Problem>(
    n: sys::CNLP_Index,
    x: *const sys::CNLP_Number,
    new_x: sys::CNLP_Bool,
    obj_factor: sys::CNLP_Number,
    m: sys::CNLP_Index,
    lambda: *const sys::CNLP_Number,
    new_lambda: sys::CNLP_Bool,
    nele_hess: sys::CNLP_Index,
    i_row: *mut sys::CNLP_Index,
    j_col: *mut sys::CNLP_Index,
    values: *mut sys::CNLP_Number,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    guarded::<P>(ud, |cb| {
        let nnz = nele_hess as usize;
        if !cb.exact_hessian || nnz != cb.hess_rows.len() {
            return false;
        }
        if values.is_null() {
            if nnz > 0 {
                std::slice::from_raw_parts_mut(i_row, nnz).copy_from_slice(&cb.hess_rows);
                std::slice::from_raw_parts_mut(j_col, nnz).copy_from_slice(&cb.hess_cols);
            }
            true
        } else {
            cb.problem.hessian_values(
                slice(x, n as usize),
                new_x != 0,
                obj_factor,
                slice(lambda, m as usize),
                new_lambda != 0,
                slice_mut(values, nnz),
            )
        }
    })
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn intermediate_cb<P: Problem>(
    _alg_mod: sys::CNLP_AlgorithmMode,
    iter_count: sys::CNLP_Index,
    obj_value: sys::CNLP_Number,
    inf_pr: sys::CNLP_Number,
    inf_du: sys::CNLP_Number,
    _mu: sys::CNLP_Number,
    _d_norm: sys::CNLP_Number,
    _regularization_size: sys::CNLP_Number,
    _alpha_du: sys::CNLP_Number,
    _alpha_pr: sys::CNLP_Number,
    _ls_trials: sys::CNLP_Index,
    ud: sys::CNLP_UserDataPtr,
) -> sys::CNLP_Bool {
    // `guarded` already returns false (stopping Ipopt) once a callback has panicked.
    guarded::<P>(ud, |cb| {
        cb.progress = Progress {
            iterations: u32::try_from(iter_count).unwrap_or(0),
            objective: obj_value,
            inf_pr,
            inf_du,
        };
        let now = Instant::now();
        // The first call comes after the solve's set-up, not after an iteration.
        if let Some(last) = cb.last_iteration.replace(now) {
            cb.longest_iteration = cb.longest_iteration.max(now - last);
        }
        if cancel_requested() {
            cb.deadline_hit = true;
            return false;
        }
        match cb.deadline {
            Some(deadline) if now + cb.longest_iteration >= deadline => {
                cb.deadline_hit = true;
                return false;
            }
            _ => {}
        }
        match cb.budget {
            // A budget has at least 1 iteration (validated), so the first call, the starting
            // point (iteration 0), is never a stop.
            Some(b) if cb.progress.iterations >= b.iterations && inf_pr <= b.max_violation => {
                cb.budget_hit = true;
                false
            }
            _ => true,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// min Σ (x_i - i - 1)², 0 <= x_i <= 10, no constraints (m = 0: Ipopt passes null vectors);
    /// its Hessian (evaluated once per iteration) takes the given time.
    struct Separable(usize, Duration);

    impl Problem for Separable {
        fn num_variables(&self) -> usize {
            self.0
        }
        fn num_constraints(&self) -> usize {
            0
        }
        fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
            lower.fill(0.0);
            upper.fill(10.0);
        }
        fn constraint_bounds(&self, _: &mut [f64], _: &mut [f64]) {}
        fn initial_point(&self, x: &mut [f64]) {
            x.fill(5.0);
        }
        fn objective(&mut self, x: &[f64], _: bool) -> Option<f64> {
            Some(
                x.iter()
                    .enumerate()
                    .map(|(i, v)| (v - i as f64 - 1.0).powi(2))
                    .sum(),
            )
        }
        fn objective_gradient(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
            for (i, (g, v)) in g.iter_mut().zip(x).enumerate() {
                *g = 2.0 * (v - i as f64 - 1.0);
            }
            true
        }
        fn constraints(&mut self, _: &[f64], _: bool, _: &mut [f64]) -> bool {
            true
        }
        fn jacobian_structure(&self) -> Vec<(usize, usize)> {
            Vec::new()
        }
        fn jacobian_values(&mut self, _: &[f64], _: bool, _: &mut [f64]) -> bool {
            true
        }
        fn hessian_structure(&self) -> Vec<(usize, usize)> {
            (0..self.0).map(|i| (i, i)).collect()
        }
        fn hessian_values(
            &mut self,
            _: &[f64],
            _: bool,
            obj_factor: f64,
            _: &[f64],
            _: bool,
            values: &mut [f64],
        ) -> bool {
            std::thread::sleep(self.1);
            values.fill(2.0 * obj_factor);
            true
        }
    }

    #[test]
    fn unconstrained_problem_solves() {
        let mut solver = Solver::new(Separable(3, Duration::ZERO), &Options::default()).unwrap();
        for start in [Start::Cold, Start::WarmFromLast, Start::Primal(&[1.0; 3])] {
            let r = solver.solve(start, None).unwrap();
            assert_eq!(r.status, Status::Converged, "{r:?}");
            for (i, x) in solver.solution().x.iter().enumerate() {
                assert!((x - i as f64 - 1.0).abs() < 1e-7, "{x}");
            }
            assert!(solver.solution().lambda.is_empty());
        }
    }

    #[test]
    fn a_cancel_flag_set_from_another_thread_stops_the_solve_at_its_next_iteration() {
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::sync::Arc;
        let iteration = Duration::from_millis(50);
        let mut solver = Solver::new(Separable(3, iteration), &Options::default()).unwrap();
        let flag = Arc::new(AtomicBool::new(false));
        watch_cancel_flag(Some(flag.clone()));
        let setter = {
            let flag = flag.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(60));
                flag.store(true, Ordering::Relaxed);
            })
        };
        let started = Instant::now();
        let cut = solver.solve(Start::Cold, None).unwrap();
        let took = started.elapsed();
        setter.join().unwrap();
        assert_eq!(cut.status, Status::DeadlineReached, "{cut:?}");
        // Stopped at the iteration after the flag, not at convergence.
        assert!(took < iteration * 3, "{took:?}");
        // Once cleared (or unwatched), solves run to the end again.
        flag.store(false, Ordering::Relaxed);
        let free = solver.solve(Start::Cold, None).unwrap();
        assert_eq!(free.status, Status::Converged, "{free:?}");
        watch_cancel_flag(None);
    }

    #[test]
    fn a_solve_does_not_start_an_iteration_that_would_end_past_its_deadline() {
        let iteration = Duration::from_millis(100);
        let mut solver = Solver::new(Separable(3, iteration), &Options::default()).unwrap();
        let free = solver.solve(Start::Cold, None).unwrap();
        assert_eq!(free.status, Status::Converged, "{free:?}");
        assert!(free.iterations >= 3, "{free:?}");
        // The deadline falls in the middle of the second iteration: once the
        // first has shown how long one takes, the second is not started.
        let deadline = Instant::now() + iteration * 3 / 2;
        let cut = solver.solve(Start::Cold, Some(deadline)).unwrap();
        assert_eq!(cut.status, Status::DeadlineReached, "{cut:?}");
        assert_eq!(cut.iterations, 1, "{cut:?}");
    }

    #[test]
    fn the_jacobian_memo_answers_only_for_the_same_point_in_the_same_solve() {
        let mut memo = JacobianMemo::default();
        assert!(memo.lookup(&[1.0, 2.0]).is_none());
        memo.store(&[1.0, 2.0], &[3.0, 4.0, 5.0]);
        assert_eq!(memo.lookup(&[1.0, 2.0]), Some(&[3.0, 4.0, 5.0][..]));
        assert!(memo.lookup(&[1.0, 2.0 + 1e-15]).is_none());
        assert!(memo.lookup(&[1.0]).is_none());
        // -0.0 == 0.0, but the problem may tell them apart: only identical bits match.
        memo.store(&[0.0], &[1.0]);
        assert!(memo.lookup(&[-0.0]).is_none());
        // A new solve (the problem's data may have changed) starts with no memo.
        memo.valid = false;
        assert!(memo.lookup(&[0.0]).is_none());
    }

    #[test]
    fn status_classification() {
        assert_eq!(classify(0, false, false), Status::Converged);
        assert_eq!(classify(6, false, false), Status::Converged);
        assert_eq!(classify(1, false, false), Status::Acceptable);
        assert_eq!(classify(2, false, false), Status::Infeasible);
        assert_eq!(classify(5, true, false), Status::DeadlineReached);
        assert_eq!(classify(5, false, false), Status::Failed);
        assert_eq!(classify(-1, false, false), Status::IterationLimit);
        assert_eq!(classify(-4, false, false), Status::IterationLimit);
        assert_eq!(classify(5, false, true), Status::Truncated);
        // A deadline and a budget met at once: the deadline is what the caller must know.
        assert_eq!(classify(5, true, true), Status::DeadlineReached);
        for raw in [3, 4, -2, -3, -10, -11, -13, -100, -101, -102, -199] {
            assert_eq!(classify(raw, false, false), Status::Failed, "{raw}");
        }
    }

    /// What switching between cold and warm mode costs per solve (two Ipopt option writes).
    /// `cargo test --release -p freepush-ipopt --lib -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn cost_of_switching_start_mode() {
        let mut solver = Solver::new(Separable(3, Duration::ZERO), &Options::default()).unwrap();
        let rounds = 100_000;
        let t0 = Instant::now();
        for i in 0..rounds {
            solver.set_start_mode_options(i % 2 == 0).unwrap();
        }
        let per_switch = t0.elapsed() / rounds;
        println!("switching warm_start_init_point + mu_init: {per_switch:?} per switch");
    }
}
