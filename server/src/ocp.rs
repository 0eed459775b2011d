//! The free-pushing optimal control problem (paper eq. 16, MODEL.md section
//! 5) transcribed for Ipopt by multiple shooting with RK4, with its exact
//! sparse constraint Jacobian and Lagrangian Hessian.
//!
//! Decision vector, interval by interval: `[u⁰, x¹, u¹, x², …, uᴺ⁻¹, xᴺ]`
//! (11 numbers per interval). The measured state `x⁰` is a parameter, not a
//! variable, so bounds never change between solves. Constraints: the
//! shooting gaps `xᵏ⁺¹ - F(xᵏ, uᵏ) = 0` (9 per interval), then, if enabled,
//! `f_n(xᵏ, uᵏ) ≥ f_min` (one per interval).
//!
//! A *tracking* problem ([`PushProblem::tracking`], for path goals) adds a
//! stage cost on the object position at every interval, set before each
//! solve ([`Reference`]): the error to the reference point split along
//! the path's direction there, `w_nᵏ e_n² + w_tᵏ e_t²` (lateral and lag
//! error, as in contouring control); its terminal cost is the
//! pose goal's, on the goal set for it. The pose-goal problem is unchanged
//! by it (its own structure, its own cost).
//!
//! This module knows the model and Ipopt's problem interface, nothing of
//! how commands reach a robot.

use std::collections::BTreeMap;

use freepush_ipopt::Problem;
use freepush_model::sens::{pose_function_derivatives, pose_function_gradient, NZ, POSE_INPUTS};
use freepush_model::state::ix;
use freepush_model::{Control, Model, State, NU, NX};
use num_dual::Dual2SVec64;

use crate::config::{Config, HessianStrategy};

/// The tracking problem's reference for one state: a point, the path's
/// direction there, and the weights of the error across and along it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Reference {
    pub point: [f64; 2],
    pub heading: f64,
    pub lateral_weight: f64,
    pub lag_weight: f64,
}

/// Numbers per interval in the decision vector.
pub const BLOCK: usize = NU + NX;
const INF: f64 = 1e20;
const UNUSED: usize = usize::MAX;

/// Where `uᵏ` starts in the decision vector.
pub fn u_index(k: usize) -> usize {
    BLOCK * k
}

/// Where `xᵏ` (k ≥ 1) starts in the decision vector.
pub fn x_index(k: usize) -> usize {
    debug_assert!(k >= 1);
    BLOCK * (k - 1) + NU
}

/// The NLP that Ipopt sees; owned by the solver in [`crate::ocp_solver`].
pub struct PushProblem {
    model: Model,
    horizon: usize,
    dt: f64,
    substeps: usize,
    q: [f64; 3],
    r: [f64; 2],
    stage_weight: f64,
    min_push_force: Option<f64>,
    exact_hessian: bool,
    /// Whether this is a tracking problem (stage references at every interval).
    tracking: bool,
    /// Tracking only: reference position and weight of `xᵏ`, k = 1..=N (index k-1).
    refs: Vec<Reference>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    x0: State,
    goal: [f64; 3],
    /// Start used by `Start::Cold`.
    guess: Vec<f64>,
    jac_nnz: usize,
    /// Hessian value slot of each (row ≥ col) pair of an interval's reduced
    /// inputs `[xᵏ reduced (7), uᵏ (2)]`; [`UNUSED`] where absent.
    hess_z: Vec<[[usize; NZ]; NZ]>,
    /// Hessian slots of the pose inputs of each `xᵏ`, k = 1..=N (index k-1).
    hess_pose: Vec<[[usize; 5]; 5]>,
    hess_nnz: usize,
    hess_structure: Vec<(usize, usize)>,
}

/// Variable index of the reduced input `a` (0..9) of interval `k`, if it
/// is a variable (for k = 0 the state is the fixed `x⁰`).
fn reduced_var(k: usize, a: usize) -> Option<usize> {
    if a < 7 {
        (k >= 1).then(|| x_index(k) + 2 + a)
    } else {
        Some(u_index(k) + a - 7)
    }
}

impl PushProblem {
    /// The pose-goal problem.
    pub fn new(config: &Config) -> Self {
        Self::build(config, false)
    }

    /// The tracking problem (path goals): references all at the start
    /// with zero weight until set ([`PushProblem::references_mut`]).
    pub fn tracking(config: &Config) -> Self {
        Self::build(config, true)
    }

    fn build(config: &Config, tracking: bool) -> Self {
        let mpc = &config.mpc;
        let n = mpc.horizon;
        let mut lower = vec![-INF; BLOCK * n];
        let mut upper = vec![INF; BLOCK * n];
        let robot = &config.robot;
        for k in 0..n {
            let u = u_index(k);
            (lower[u], upper[u]) = (-robot.a_max, robot.a_max);
            (lower[u + 1], upper[u + 1]) = (-robot.xi_max, robot.xi_max);
            let x = x_index(k + 1);
            (lower[x + ix::V], upper[x + ix::V]) = (0.0, robot.v_max);
            (lower[x + ix::OMEGA], upper[x + ix::OMEGA]) = (-robot.omega_max, robot.omega_max);
            (lower[x + ix::PHI], upper[x + ix::PHI]) = (-config.phi_max(), config.phi_max());
            (lower[x + ix::D], upper[x + ix::D]) = (-config.d_max(), config.d_max());
        }
        let mut p = Self {
            model: config.model(),
            horizon: n,
            dt: mpc.dt,
            substeps: mpc.substeps,
            q: mpc.q,
            r: mpc.r,
            stage_weight: mpc.stage_position_weight,
            min_push_force: mpc.min_push_force,
            exact_hessian: mpc.hessian == HessianStrategy::Exact,
            tracking,
            refs: vec![Reference::default(); n],
            lower,
            upper,
            x0: [0.0; NX],
            goal: [0.0; 3],
            guess: vec![0.0; BLOCK * n],
            jac_nnz: 0,
            hess_z: Vec::new(),
            hess_pose: Vec::new(),
            hess_nnz: 0,
            hess_structure: Vec::new(),
        };
        p.jac_nnz = p.jacobian_structure().len();
        p.build_hessian_structure();
        p.set_guess_rollout(&|_, _| [0.0, 0.0]);
        p
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn substeps(&self) -> usize {
        self.substeps
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    pub fn set_initial_state(&mut self, x0: State) {
        self.x0 = x0;
    }

    pub fn initial_state(&self) -> &State {
        &self.x0
    }

    pub fn set_goal(&mut self, goal: [f64; 3]) {
        self.goal = goal;
    }

    pub fn goal(&self) -> [f64; 3] {
        self.goal
    }

    pub fn is_tracking(&self) -> bool {
        self.tracking
    }

    /// Tracking problems: the reference position and weight of each state
    /// `xᵏ`, k = 1..=N (index k-1), to be set before each solve.
    pub fn references_mut(&mut self) -> &mut [Reference] {
        debug_assert!(self.tracking);
        &mut self.refs
    }

    /// Variable bounds (constant for a given configuration).
    pub fn bounds(&self) -> (&[f64], &[f64]) {
        (&self.lower, &self.upper)
    }

    /// Fills the cold-start guess by rolling the OCP's own dynamics out
    /// from `x⁰` under `policy(k, xᵏ)`, with controls and states kept
    /// inside their bounds, so the guess is feasible or nearly so.
    pub fn set_guess_rollout(&mut self, policy: &dyn Fn(usize, &State) -> Control) {
        let mut guess = std::mem::take(&mut self.guess);
        self.rollout_into(&mut guess, policy);
        self.guess = guess;
    }

    /// Rolls out `policy` from `x⁰` into a decision vector.
    pub fn rollout_into(&self, w: &mut [f64], policy: &dyn Fn(usize, &State) -> Control) {
        let mut x = self.x0;
        for k in 0..self.horizon {
            let raw = policy(k, &x);
            let u = u_index(k);
            for j in 0..NU {
                w[u + j] = raw[j].clamp(self.lower[u + j], self.upper[u + j]);
            }
            x = self
                .model
                .rk4(&x, &[w[u], w[u + 1]], self.dt, self.substeps);
            let xi = x_index(k + 1);
            for i in 0..NX {
                x[i] = x[i].clamp(self.lower[xi + i], self.upper[xi + i]);
                w[xi + i] = x[i];
            }
        }
    }

    /// The state `xᵏ` of a decision vector (k = 0 is the parameter `x⁰`).
    pub fn state(&self, w: &[f64], k: usize) -> State {
        if k == 0 {
            self.x0
        } else {
            std::array::from_fn(|i| w[x_index(k) + i])
        }
    }

    pub fn control(&self, w: &[f64], k: usize) -> Control {
        [w[u_index(k)], w[u_index(k) + 1]]
    }

    /// Objective terms of the object pose at state `xᵏ`: terminal and
    /// stage costs.
    fn pose_cost<T: freepush_model::Scalar>(&self, p: [T; 3], k: usize) -> T {
        if self.tracking {
            return self.tracking_cost(p, k);
        }
        let g = self.goal;
        let dx = p[0] - g[0];
        let dy = p[1] - g[1];
        let c = (dx * dx + dy * dy) * self.stage_weight;
        if k == self.horizon {
            self.plus_terminal_cost(c, p)
        } else {
            c
        }
    }

    /// `c` plus the terminal cost of the pose goal, Q-weighted, at pose `p`.
    fn plus_terminal_cost<T: freepush_model::Scalar>(&self, mut c: T, p: [T; 3]) -> T {
        let g = self.goal;
        let dx = p[0] - g[0];
        let dy = p[1] - g[1];
        c += dx * dx * self.q[0] + dy * dy * self.q[1];
        if self.q[2] != 0.0 {
            c += ((p[2] - g[2]).cos() * -1.0 + 1.0) * (2.0 * self.q[2]);
        }
        c
    }

    /// The tracking problem's cost at `xᵏ`: the reference term, and at
    /// k = N the pose goal's terminal terms.
    fn tracking_cost<T: freepush_model::Scalar>(&self, p: [T; 3], k: usize) -> T {
        let r = &self.refs[k - 1];
        let dx = p[0] - r.point[0];
        let dy = p[1] - r.point[1];
        let (sin, cos) = r.heading.sin_cos();
        let lag = dx * cos + dy * sin;
        let lateral = dy * cos - dx * sin;
        let c = lateral * lateral * r.lateral_weight + lag * lag * r.lag_weight;
        if k == self.horizon {
            self.plus_terminal_cost(c, p)
        } else {
            c
        }
    }

    fn pose_cost_derivatives(&self, x: &State, k: usize) -> (f64, [f64; 5], [[f64; 5]; 5]) {
        pose_function_derivatives(&self.model, x, |p: [Dual2SVec64<5>; 3]| {
            self.pose_cost(p, k)
        })
    }

    fn has_pose_cost(&self, k: usize) -> bool {
        k == self.horizon || self.stage_weight > 0.0 || self.tracking
    }

    fn build_hessian_structure(&mut self) {
        let n = self.horizon;
        let mut slots: BTreeMap<(usize, usize), usize> = BTreeMap::new();
        let mut slot = |r: usize, c: usize| {
            let key = (r.max(c), r.min(c));
            let next = slots.len();
            *slots.entry(key).or_insert(next)
        };
        let mut hess_z = vec![[[UNUSED; NZ]; NZ]; n];
        for (k, table) in hess_z.iter_mut().enumerate() {
            for a in 0..NZ {
                for b in 0..=a {
                    if let (Some(ra), Some(rb)) = (reduced_var(k, a), reduced_var(k, b)) {
                        table[a][b] = slot(ra, rb);
                    }
                }
            }
        }
        let mut hess_pose = vec![[[UNUSED; 5]; 5]; n];
        for k in 1..=n {
            if !self.has_pose_cost(k) {
                continue;
            }
            for a in 0..5 {
                for b in 0..=a {
                    hess_pose[k - 1][a][b] =
                        slot(x_index(k) + POSE_INPUTS[a], x_index(k) + POSE_INPUTS[b]);
                }
            }
        }
        let mut structure = vec![(0, 0); slots.len()];
        for (&(r, c), &s) in &slots {
            structure[s] = (r, c);
        }
        self.hess_z = hess_z;
        self.hess_pose = hess_pose;
        self.hess_nnz = structure.len();
        self.hess_structure = structure;
    }

    /// Visits the constraint Jacobian in its fixed order; `jac(k)` gives
    /// the step Jacobian of interval k and `fgrad(k)` the push-force
    /// gradient (only called when values are wanted).
    fn visit_jacobian(
        &self,
        step: &mut dyn FnMut(usize) -> [[f64; BLOCK]; NX],
        force: &mut dyn FnMut(usize) -> [f64; NZ],
        emit: &mut dyn FnMut(usize, usize, f64),
    ) {
        let n = self.horizon;
        for k in 0..n {
            let jac = step(k);
            for i in 0..NX {
                let row = NX * k + i;
                emit(row, x_index(k + 1) + i, 1.0);
                for j in 0..NU {
                    emit(row, u_index(k) + j, -jac[i][NX + j]);
                }
                if k >= 1 {
                    for c in 0..NX {
                        if c >= 2 || c == i {
                            emit(row, x_index(k) + c, -jac[i][c]);
                        }
                    }
                }
            }
        }
        if self.min_push_force.is_some() {
            for k in 0..n {
                let g = force(k);
                for (a, &ga) in g.iter().enumerate() {
                    if let Some(col) = reduced_var(k, a) {
                        emit(NX * n + k, col, ga);
                    }
                }
            }
        }
    }
}

impl Problem for PushProblem {
    fn num_variables(&self) -> usize {
        BLOCK * self.horizon
    }

    fn num_constraints(&self) -> usize {
        NX * self.horizon
            + if self.min_push_force.is_some() {
                self.horizon
            } else {
                0
            }
    }

    fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower.copy_from_slice(&self.lower);
        upper.copy_from_slice(&self.upper);
    }

    fn constraint_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        let gaps = NX * self.horizon;
        lower[..gaps].fill(0.0);
        upper[..gaps].fill(0.0);
        if let Some(f) = self.min_push_force {
            lower[gaps..].fill(f);
            upper[gaps..].fill(INF);
        }
    }

    fn initial_point(&self, x: &mut [f64]) {
        x.copy_from_slice(&self.guess);
    }

    fn objective(&mut self, w: &[f64], _new_x: bool) -> Option<f64> {
        let mut f = 0.0;
        for k in 0..self.horizon {
            let u = self.control(w, k);
            f += self.r[0] * u[0] * u[0] + self.r[1] * u[1] * u[1];
            if self.has_pose_cost(k + 1) {
                let pose = self.model.object_pose(&self.state(w, k + 1));
                f += self.pose_cost(pose, k + 1);
            }
        }
        f.is_finite().then_some(f)
    }

    fn objective_gradient(&mut self, w: &[f64], _new_x: bool, grad: &mut [f64]) -> bool {
        grad.fill(0.0);
        for k in 0..self.horizon {
            let u = u_index(k);
            grad[u] = 2.0 * self.r[0] * w[u];
            grad[u + 1] = 2.0 * self.r[1] * w[u + 1];
            if self.has_pose_cost(k + 1) {
                let x = self.state(w, k + 1);
                let g = pose_function_gradient(&self.model, &x, |p| self.pose_cost(p, k + 1));
                for (a, &i) in POSE_INPUTS.iter().enumerate() {
                    grad[x_index(k + 1) + i] += g[a];
                }
            }
        }
        grad.iter().all(|g| g.is_finite())
    }

    fn constraints(&mut self, w: &[f64], _new_x: bool, g: &mut [f64]) -> bool {
        let n = self.horizon;
        for k in 0..n {
            let next = self.model.rk4(
                &self.state(w, k),
                &self.control(w, k),
                self.dt,
                self.substeps,
            );
            let xi = x_index(k + 1);
            for i in 0..NX {
                g[NX * k + i] = w[xi + i] - next[i];
            }
        }
        if self.min_push_force.is_some() {
            for k in 0..n {
                g[NX * n + k] = self
                    .model
                    .push_force(&self.state(w, k), &self.control(w, k));
            }
        }
        g.iter().all(|v| v.is_finite())
    }

    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        let mut s = Vec::new();
        self.visit_jacobian(
            &mut |_| [[0.0; BLOCK]; NX],
            &mut |_| [0.0; NZ],
            &mut |r, c, _| s.push((r, c)),
        );
        s
    }

    fn jacobian_values(&mut self, w: &[f64], _new_x: bool, values: &mut [f64]) -> bool {
        debug_assert_eq!(values.len(), self.jac_nnz);
        let mut idx = 0;
        let this = &*self;
        this.visit_jacobian(
            &mut |k| {
                this.model
                    .step_jacobian(
                        &this.state(w, k),
                        &this.control(w, k),
                        this.dt,
                        this.substeps,
                    )
                    .jac
            },
            &mut |k| {
                this.model
                    .push_force_gradient(&this.state(w, k), &this.control(w, k))
                    .1
            },
            &mut |_, _, v| {
                values[idx] = v;
                idx += 1;
            },
        );
        values.iter().all(|v| v.is_finite())
    }

    fn hessian_structure(&self) -> Vec<(usize, usize)> {
        if self.exact_hessian {
            self.hess_structure.clone()
        } else {
            Vec::new()
        }
    }

    fn hessian_values(
        &mut self,
        w: &[f64],
        _new_x: bool,
        obj_factor: f64,
        lambda: &[f64],
        _new_lambda: bool,
        values: &mut [f64],
    ) -> bool {
        values.fill(0.0);
        let n = self.horizon;
        for k in 0..n {
            let x = self.state(w, k);
            let u = self.control(w, k);
            // The gap is xᵏ⁺¹ - F: its curvature is that of -λᵀF.
            let l: [f64; NX] = std::array::from_fn(|i| -lambda[NX * k + i]);
            let mut h = self.model.step_hessian(&x, &u, self.dt, self.substeps, &l);
            if self.min_push_force.is_some() {
                let mu = lambda[NX * n + k];
                if mu != 0.0 {
                    let hf = self.model.push_force_hessian(&x, &u);
                    for a in 0..NZ {
                        for b in 0..NZ {
                            h[a][b] += mu * hf[a][b];
                        }
                    }
                }
            }
            h[7][7] += obj_factor * 2.0 * self.r[0];
            h[8][8] += obj_factor * 2.0 * self.r[1];
            let table = &self.hess_z[k];
            for a in 0..NZ {
                for b in 0..=a {
                    if table[a][b] != UNUSED {
                        values[table[a][b]] += h[a][b];
                    }
                }
            }
        }
        for k in 1..=n {
            if !self.has_pose_cost(k) {
                continue;
            }
            let (_, _, h) = self.pose_cost_derivatives(&self.state(w, k), k);
            let table = &self.hess_pose[k - 1];
            for a in 0..5 {
                for b in 0..=a {
                    values[table[a][b]] += obj_factor * h[a][b];
                }
            }
        }
        values.iter().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    //! The assembled sparse derivatives of the NLP against central finite
    //! differences of the NLP's own functions, with every optional term on.

    use super::*;

    /// The pose-goal problem, or the tracking one with references set.
    fn problem_of(tracking: bool) -> PushProblem {
        let mut config = Config::default();
        config.mpc.horizon = 4;
        config.mpc.substeps = 2;
        config.mpc.stage_position_weight = 0.3;
        config.mpc.q = [1.0, 2.0, 0.5];
        config.mpc.min_push_force = Some(0.1);
        let mut p = if tracking {
            PushProblem::tracking(&config)
        } else {
            PushProblem::new(&config)
        };
        p.set_initial_state([0.1, -0.2, 0.3, 0.15, 0.1, 0.2, 0.05, 0.1, -0.05]);
        p.set_goal([1.5, 0.7, 0.4]);
        if tracking {
            for (i, r) in p.references_mut().iter_mut().enumerate() {
                let k = (i + 1) as f64;
                *r = Reference {
                    point: [0.5 + 0.1 * k, -0.05 * k],
                    heading: 0.4 * k,
                    lateral_weight: [0.7, 1.3, 0.0, 2.0][i],
                    lag_weight: 0.3 * k,
                };
            }
        }
        p
    }

    fn point(p: &PushProblem) -> Vec<f64> {
        // A point off the dynamics (non-zero gaps) with every variable moved.
        let mut w = vec![0.0; p.num_variables()];
        p.rollout_into(&mut w, &|k, _| [0.2 - 0.1 * k as f64, 0.3]);
        for (i, wi) in w.iter_mut().enumerate() {
            *wi += 0.01 * ((i * 7 % 11) as f64 - 5.0);
        }
        w
    }

    fn lagrangian_gradient(p: &mut PushProblem, w: &[f64], sigma: f64, lambda: &[f64]) -> Vec<f64> {
        let n = p.num_variables();
        let mut grad = vec![0.0; n];
        assert!(p.objective_gradient(w, true, &mut grad));
        let structure = p.jacobian_structure();
        let mut values = vec![0.0; structure.len()];
        assert!(p.jacobian_values(w, true, &mut values));
        let mut g: Vec<f64> = grad.iter().map(|x| sigma * x).collect();
        for (&(r, c), v) in structure.iter().zip(&values) {
            g[c] += lambda[r] * v;
        }
        g
    }

    #[test]
    fn gradient_and_jacobian_match_finite_differences() {
        for tracking in [false, true] {
            check_gradient_and_jacobian(problem_of(tracking));
        }
    }

    fn check_gradient_and_jacobian(mut p: PushProblem) {
        let w = point(&p);
        let (n, m) = (p.num_variables(), p.num_constraints());
        let mut grad = vec![0.0; n];
        assert!(p.objective_gradient(&w, true, &mut grad));
        let structure = p.jacobian_structure();
        let mut values = vec![0.0; structure.len()];
        assert!(p.jacobian_values(&w, true, &mut values));
        let mut dense = vec![vec![0.0; n]; m];
        for (&(r, c), v) in structure.iter().zip(&values) {
            dense[r][c] += v;
        }
        let h = 1e-6;
        for j in 0..n {
            let (mut wp, mut wm) = (w.clone(), w.clone());
            wp[j] += h;
            wm[j] -= h;
            let fd =
                (p.objective(&wp, true).unwrap() - p.objective(&wm, true).unwrap()) / (2.0 * h);
            assert!(
                (fd - grad[j]).abs() < 1e-6 * (1.0 + fd.abs()),
                "∂f/∂w{j}: {} vs {fd}",
                grad[j]
            );
            let (mut gp, mut gm) = (vec![0.0; m], vec![0.0; m]);
            assert!(p.constraints(&wp, true, &mut gp));
            assert!(p.constraints(&wm, true, &mut gm));
            for i in 0..m {
                let fd = (gp[i] - gm[i]) / (2.0 * h);
                assert!(
                    (fd - dense[i][j]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "∂g{i}/∂w{j}: {} vs {fd}",
                    dense[i][j]
                );
            }
        }
    }

    #[test]
    fn hessian_matches_finite_differences_of_the_lagrangian_gradient() {
        for tracking in [false, true] {
            check_hessian(problem_of(tracking));
        }
    }

    fn check_hessian(mut p: PushProblem) {
        p.exact_hessian = true;
        let w = point(&p);
        let (n, m) = (p.num_variables(), p.num_constraints());
        let lambda: Vec<f64> = (0..m).map(|i| ((i * 5 % 7) as f64 - 3.0) * 0.2).collect();
        let sigma = 0.7;
        let structure = p.hessian_structure();
        assert!(
            structure.iter().all(|&(r, c)| r >= c),
            "lower triangle only"
        );
        let mut values = vec![0.0; structure.len()];
        assert!(p.hessian_values(&w, true, sigma, &lambda, true, &mut values));
        let mut dense = vec![vec![0.0; n]; n];
        for (&(r, c), v) in structure.iter().zip(&values) {
            dense[r][c] += v;
            if r != c {
                dense[c][r] += v;
            }
        }
        let h = 1e-5;
        for j in 0..n {
            let (mut wp, mut wm) = (w.clone(), w.clone());
            wp[j] += h;
            wm[j] -= h;
            let gp = lagrangian_gradient(&mut p, &wp, sigma, &lambda);
            let gm = lagrangian_gradient(&mut p, &wm, sigma, &lambda);
            for i in 0..n {
                let fd = (gp[i] - gm[i]) / (2.0 * h);
                assert!(
                    (fd - dense[i][j]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "H[{i}][{j}]: {} vs {fd}",
                    dense[i][j]
                );
            }
        }
    }

    #[test]
    fn limited_memory_mode_reports_no_hessian_structure() {
        let mut config = Config::default();
        config.mpc.hessian = HessianStrategy::LimitedMemory;
        assert!(PushProblem::new(&config).hessian_structure().is_empty());
    }
}
