//! The free-pushing optimal control problem (paper eq. 16, docs/model.md
//! section 5) transcribed for Ipopt by multiple shooting with RK4, with its exact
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
//! error, as in contouring control), and `w_φᵏ (φᵏ)²`, which damps the
//! box's swing on the robot (the controller weighs it where the path is
//! straight); its terminal cost is the pose goal's, on the goal set for
//! it. The pose-goal problem is unchanged by it (its own structure, its
//! own cost).
//!
//! A *stable* problem (`mpc.mode = "stable"`, the stable-pushing baseline
//! of docs/model.md section 7) has the same variables, cost and structure, but
//! holds the contact sticking, and adds two linear rows per interval that
//! bound the robot's path curvature by the contact's friction cone
//! ([`curvature_band`]): its dynamics `F` are the robot's rows of the
//! model's RK4 step (which never depend on the contact) with the contact
//! rows replaced by `φᵏ⁺¹ = φᵏ, dᵏ⁺¹ = dᵏ, φ̇ᵏ⁺¹ = ḋᵏ⁺¹ = 0`. The shooting
//! gaps then chain φ and d to the measured `x⁰` (a parameter), so every
//! solve holds them at the values measured at that step without changing
//! a bound, and the problem keeps the free one's sparsity: equality rows
//! with a unit entry on `xᵏ⁺¹`, full row rank, which Ipopt satisfies in
//! one Newton step from any warm start.
//!
//! This module knows the model and Ipopt's problem interface, nothing of
//! how commands reach a robot.

use std::collections::BTreeMap;

use freepush_ipopt::Problem;
use freepush_model::sens::{
    pose_function_derivatives, pose_function_gradient, StepTape, NZ, POSE_INPUTS,
};
use freepush_model::state::ix;
use freepush_model::{Control, Model, State, NU, NX};
use num_dual::Dual2SVec64;

use crate::config::{Config, HessianStrategy, MpcMode};

/// The tracking problem's reference for one state: a point, the path's
/// direction there, and the weights of the error across and along it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Reference {
    pub point: [f64; 2],
    pub heading: f64,
    pub lateral_weight: f64,
    pub lag_weight: f64,
    /// Weight of (φ − `contact_angle`)², φ the box's yaw on the robot, at
    /// this state: damps the box's swing about the angle the path's bend
    /// needs (`mpc.contact_angle_weight`).
    pub contact_weight: f64,
    /// The φ this state is pushed at, rad: the angle a steady push along
    /// the path's curvature holds (docs/model.md section 7); 0 on a
    /// straight.
    pub contact_angle: f64,
}

/// The curvature band `[κ_lo, κ_hi]` (1/m) of a sticking push with the
/// robot centre `s = depth/2 + radius` behind the box centre and offset
/// `d` along the face, contact friction `μ_c` (docs/model.md section 7).
///
/// Derivation (quasi-static pushing with an ellipsoidal limit surface,
/// Lynch & Mason 1996; Zhou et al. 2019), in the box frame, pusher square
/// to the face (φ = 0, where every stable push starts): robot and box move
/// as one body with box twist `(v_x, v_y, ω)`; the robot centre at
/// `(-s, d)` moves at `(v_x - ω d, v_y - ω s)`, and since the robot cannot
/// move sideways, `v_y = s ω`, its forward speed is `v = v_x - ω d` and
/// its turn rate is `ω`. The limit surface maps the contact wrench
/// `(F_n, F_t, M)` to the twist `∝ (F_n, F_t, M / c²)`, so
/// `v_y = s ω` needs `F_t = s M / c²` and the curvature is
///
/// ```text
///     κ = ω / v = (F_t / s) / (F_n - d F_t / s) = t / (s - d t),   t = F_t / F_n.
/// ```
///
/// The friction cone `|t| ≤ μ_c` and `κ` increasing in `t` give
/// `κ ∈ [-μ_c / (s + μ_c d), μ_c / (s - μ_c d)]`, `|κ| ≤ μ_c / s` at
/// `d = 0`. The limit surface's `c` (the pressure distribution) drops out,
/// because the wheel axis pins the rotation centre; it enters only the
/// moment the contact must carry, `M = c² F_t / s`, which is taken as
/// available (a line contact, Lynch & Mason's stable pushing). A point
/// contact carries none: the box then turns on the robot, which the next
/// step measures and holds instead. The band is the friction cone's
/// necessary condition, not a guarantee.
pub fn curvature_band(s: f64, d: f64, mu: f64) -> (f64, f64) {
    (-mu / (s + mu * d), mu / (s - mu * d))
}

/// Where φ is among an interval's reduced inputs (the Hessian blocks of
/// the dynamics) and among the pose cost's inputs ([`POSE_INPUTS`]).
const PHI_Z: usize = ix::PHI - 2;
const PHI_POSE: usize = 3;
const _: () = assert!(POSE_INPUTS[PHI_POSE] == ix::PHI);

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

/// The NLP that Ipopt sees; owned by the solver of a [`crate::Controller`].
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
    /// Stable mode: the contact is held sticking (see the module doc).
    stable: bool,
    /// Stable mode: contact friction μ_c and the robot centre's distance
    /// behind the box centre, `s = depth/2 + radius`.
    contact_mu: f64,
    contact_s: f64,
    /// Stable mode: the curvature band of the held contact offset.
    curvature: (f64, f64),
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
    /// Each interval's forward sweep of its last Jacobian, which its
    /// Hessian at the same point reuses.
    tapes: Vec<StepTape>,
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

/// Stable mode: the contact rows of a step `x → next` held (sticking
/// contact, no relative motion).
fn hold_contact(x: &State, next: &mut State) {
    next[ix::PHI] = x[ix::PHI];
    next[ix::D] = x[ix::D];
    next[ix::PHI_DOT] = 0.0;
    next[ix::D_DOT] = 0.0;
}

/// The Jacobian of [`hold_contact`]'s rows: unit entries on φ and d, none
/// on the rates. The robot's rows never depend on the contact.
fn hold_contact_jacobian(jac: &mut [[f64; BLOCK]; NX]) {
    for i in ix::PHI..NX {
        jac[i] = [0.0; BLOCK];
    }
    jac[ix::PHI][ix::PHI] = 1.0;
    jac[ix::D][ix::D] = 1.0;
}

impl PushProblem {
    /// The pose-goal problem.
    pub fn new(config: &Config) -> Self {
        Self::build(config, false)
    }

    /// The tracking problem (path goals): references all at the start
    /// with zero weight until set ([`PushProblem::set_references`]).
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
            stage_weight: config.terminal_stage_weight(),
            min_push_force: mpc.min_push_force,
            exact_hessian: mpc.hessian == HessianStrategy::Exact,
            stable: mpc.mode == MpcMode::Stable,
            contact_mu: mpc.stable_contact_mu,
            contact_s: config.object.depth / 2.0 + config.robot.radius,
            curvature: (0.0, 0.0),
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
            tapes: vec![StepTape::default(); n],
        };
        p.set_initial_state([0.0; NX]);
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

    /// Plans with floor friction `mu` from the next solve on (online
    /// adaptation): only the model's friction changes, so the Ipopt
    /// instance, its structures and the warm start stay valid.
    pub fn set_friction_mu(&mut self, mu: f64) {
        if mu != self.model.object.mu {
            let object = freepush_model::ObjectParams {
                mu,
                ..self.model.object
            };
            self.model = Model::new(self.model.robot, object);
            self.tapes.iter_mut().for_each(StepTape::clear);
        }
    }

    /// Sets the measured state `x⁰`; in stable mode also the curvature
    /// band of its contact offset, which the plan holds.
    pub fn set_initial_state(&mut self, x0: State) {
        self.x0 = x0;
        if self.stable {
            self.curvature = curvature_band(self.contact_s, x0[ix::D], self.contact_mu);
        }
    }

    /// Whether this is a stable-pushing problem.
    pub fn is_stable(&self) -> bool {
        self.stable
    }

    /// Stable mode: the band `[κ_lo, κ_hi]` that `ωᵏ / vᵏ` is held in.
    pub fn curvature_band(&self) -> Option<(f64, f64)> {
        self.stable.then_some(self.curvature)
    }

    /// The OCP's discrete dynamics `F(x, u)`: the model's RK4 step, or in
    /// stable mode its robot rows with the contact held.
    pub fn step(&self, x: &State, u: &Control) -> State {
        let mut next = self.model.rk4(x, u, self.dt, self.substeps);
        if self.stable {
            hold_contact(x, &mut next);
        }
        next
    }

    /// Constraint rows per interval after the shooting gaps, in their
    /// order: the push-force row, then (stable mode) the two curvature rows.
    pub fn row_groups(&self) -> Vec<usize> {
        let mut groups = Vec::new();
        if self.min_push_force.is_some() {
            groups.push(1);
        }
        if self.stable {
            groups.push(2);
        }
        groups
    }

    /// First curvature row.
    fn curvature_row(&self) -> usize {
        NX * self.horizon
            + if self.min_push_force.is_some() {
                self.horizon
            } else {
                0
            }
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

    /// Tracking problems: sets the reference position and weights of each
    /// state `xᵏ`, k = 1..=N (index k-1), before a solve (an input of the
    /// problem, as `x⁰` and the goal are).
    ///
    /// # Panics
    /// If this is not a tracking problem or `refs` is not one per interval.
    pub fn set_references(&mut self, refs: &[Reference]) {
        assert!(self.tracking, "only a tracking problem has references");
        assert_eq!(refs.len(), self.horizon, "one reference per interval");
        self.refs.copy_from_slice(refs);
    }

    /// The references of the next solve (all at the start with zero weight
    /// until set; unused by a pose-goal problem).
    pub fn references(&self) -> &[Reference] {
        &self.refs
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
            if self.stable {
                // Turn only as fast as the curvature band allows at the
                // next speed (ω and v are exact in ξ and a).
                let v = x[ix::V] + w[u] * self.dt;
                let (lo, hi) = self.curvature;
                let turn = |kappa: f64| (kappa * v - x[ix::OMEGA]) / self.dt;
                let (a, b) = (turn(lo), turn(hi));
                w[u + 1] = w[u + 1].clamp(a.min(b), a.max(b));
                w[u + 1] = w[u + 1].clamp(self.lower[u + 1], self.upper[u + 1]);
            }
            x = self.step(&x, &[w[u], w[u + 1]]);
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

    /// The weight of φ² at xᵏ (k ≥ 1): the reference's on a tracking
    /// problem; none on the pose-goal one.
    fn phi_weight(&self, k: usize) -> f64 {
        if self.tracking {
            self.refs[k - 1].contact_weight
        } else {
            0.0
        }
    }

    /// The φ that xᵏ's φ cost is taken from (k ≥ 1).
    fn phi_reference(&self, k: usize) -> f64 {
        if self.tracking {
            self.refs[k - 1].contact_angle
        } else {
            0.0
        }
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
        if self.stable {
            // ωᵏ - κ vᵏ for κ = κ_hi (≤ 0) and κ = κ_lo (≥ 0), k = 1..=N.
            let first = self.curvature_row();
            let (lo, hi) = self.curvature;
            for k in 0..n {
                let x = x_index(k + 1);
                for (j, kappa) in [hi, lo].into_iter().enumerate() {
                    let row = first + 2 * k + j;
                    emit(row, x + ix::V, -kappa);
                    emit(row, x + ix::OMEGA, 1.0);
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
        self.curvature_row() + if self.stable { 2 * self.horizon } else { 0 }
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
            lower[gaps..gaps + self.horizon].fill(f);
            upper[gaps..gaps + self.horizon].fill(INF);
        }
        if self.stable {
            let first = self.curvature_row();
            for k in 0..self.horizon {
                (lower[first + 2 * k], upper[first + 2 * k]) = (-INF, 0.0);
                (lower[first + 2 * k + 1], upper[first + 2 * k + 1]) = (0.0, INF);
            }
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
            let phi = w[x_index(k + 1) + ix::PHI] - self.phi_reference(k + 1);
            f += self.phi_weight(k + 1) * phi * phi;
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
            let phi = x_index(k + 1) + ix::PHI;
            grad[phi] += 2.0 * self.phi_weight(k + 1) * (w[phi] - self.phi_reference(k + 1));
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
            let next = self.step(&self.state(w, k), &self.control(w, k));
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
        if self.stable {
            let first = self.curvature_row();
            let (lo, hi) = self.curvature;
            for k in 0..n {
                let x = x_index(k + 1);
                let (v, omega) = (w[x + ix::V], w[x + ix::OMEGA]);
                g[first + 2 * k] = omega - hi * v;
                g[first + 2 * k + 1] = omega - lo * v;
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
        let mut tapes = std::mem::take(&mut self.tapes);
        let this = &*self;
        this.visit_jacobian(
            &mut |k| {
                let (x, u) = (this.state(w, k), this.control(w, k));
                // Only an exact Hessian uses the forward sweeps.
                let mut jac = if this.exact_hessian {
                    this.model
                        .step_jacobian_taped(&x, &u, this.dt, this.substeps, &mut tapes[k])
                        .jac
                } else {
                    this.model.step_jacobian(&x, &u, this.dt, this.substeps).jac
                };
                if this.stable {
                    hold_contact_jacobian(&mut jac);
                }
                jac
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
        self.tapes = tapes;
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
            let mut l: [f64; NX] = std::array::from_fn(|i| -lambda[NX * k + i]);
            if self.stable {
                // The held contact rows are linear: no curvature.
                l[ix::PHI..].fill(0.0);
            }
            let mut h =
                self.model
                    .step_hessian_taped(&x, &u, self.dt, self.substeps, &l, &self.tapes[k]);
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
            // φ of xᵏ (k ≥ 1; x⁰ is fixed) sits in this interval's block;
            // that of xᴺ in the terminal pose cost's, below.
            if k >= 1 {
                h[PHI_Z][PHI_Z] += obj_factor * 2.0 * self.phi_weight(k);
            }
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
        values[self.hess_pose[n - 1][PHI_POSE][PHI_POSE]] += obj_factor * 2.0 * self.phi_weight(n);
        values.iter().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    //! The assembled sparse derivatives of the NLP against central finite
    //! differences of the NLP's own functions, with every optional term on.

    use super::*;

    /// The pose-goal problem, or the tracking one with references set, in
    /// a mode (stable mode has no push-force row).
    fn problem_in(tracking: bool, mode: MpcMode) -> PushProblem {
        let mut config = Config::default();
        config.mpc.horizon = 4;
        config.mpc.substeps = 2;
        config.mpc.stage_position_weight = 0.3;
        config.mpc.route_terminal_weight = 0.3;
        config.mpc.q = [1.0, 2.0, 0.5];
        config.mpc.mode = mode;
        config.mpc.stable_contact_mu = 0.3;
        if mode == MpcMode::Free {
            config.mpc.min_push_force = Some(0.1);
        }
        let mut p = if tracking {
            PushProblem::tracking(&config)
        } else {
            PushProblem::new(&config)
        };
        p.set_initial_state([0.1, -0.2, 0.3, 0.15, 0.1, 0.2, 0.05, 0.1, -0.05]);
        p.set_goal([1.5, 0.7, 0.4]);
        if tracking {
            let refs: Vec<Reference> = (0..4)
                .map(|i| {
                    let k = (i + 1) as f64;
                    Reference {
                        point: [0.5 + 0.1 * k, -0.05 * k],
                        heading: 0.4 * k,
                        lateral_weight: [0.7, 1.3, 0.0, 2.0][i],
                        lag_weight: 0.3 * k,
                        contact_weight: 0.2 * k,
                        contact_angle: 0.1 - 0.05 * k,
                    }
                })
                .collect();
            p.set_references(&refs);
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
    fn friction_set_between_solves_changes_the_dynamics_only() {
        let config = Config::default();
        let mut p = PushProblem::new(&config);
        let x: State = [0.0, 0.0, 0.0, 0.2, 0.1, 0.2, 0.05, 0.1, -0.05];
        let u: Control = [0.1, 0.2];
        let before = p.step(&x, &u);
        let (lower, upper) = (p.bounds().0.to_vec(), p.bounds().1.to_vec());
        p.set_friction_mu(0.6);
        assert_eq!(p.model().object.mu, 0.6);
        let mut object = config.object;
        object.mu = 0.6;
        let expected = Model::new(config.robot, object).rk4(&x, &u, p.dt(), p.substeps());
        assert_eq!(p.step(&x, &u), expected);
        assert_ne!(p.step(&x, &u), before);
        assert_eq!((p.bounds().0, p.bounds().1), (&lower[..], &upper[..]));
    }

    #[test]
    fn gradient_and_jacobian_match_finite_differences() {
        for tracking in [false, true] {
            for mode in [MpcMode::Free, MpcMode::Stable] {
                check_gradient_and_jacobian(problem_in(tracking, mode));
            }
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
            for mode in [MpcMode::Free, MpcMode::Stable] {
                check_hessian(problem_in(tracking, mode));
            }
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
        // After a Jacobian at the same point the Hessian reuses its forward
        // sweeps, and after one elsewhere it must not: the same values.
        let mut jac = vec![0.0; p.jac_nnz];
        for at in [w.clone(), w.iter().map(|v| v + 1e-3).collect()] {
            assert!(p.jacobian_values(&at, true, &mut jac));
            let mut again = vec![0.0; structure.len()];
            assert!(p.hessian_values(&w, true, sigma, &lambda, true, &mut again));
            assert_eq!(values, again);
        }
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
    fn the_curvature_band_is_the_friction_cone_at_the_contact_offset() {
        let (s, mu) = (0.463, 0.1);
        let (lo, hi) = curvature_band(s, 0.0, mu);
        assert_eq!((lo, hi), (-mu / s, mu / s));
        // κ = t / (s - d t) at the cone's edges t = ±μ.
        let d = 0.25;
        let (lo, hi) = curvature_band(s, d, mu);
        assert!((hi - mu / (s - d * mu)).abs() < 1e-15);
        assert!((lo + mu / (s + d * mu)).abs() < 1e-15);
        assert!(
            lo < 0.0 && hi > 0.0 && hi > -lo,
            "an offset turns easier towards it"
        );
        assert_eq!(curvature_band(s, 0.1, 0.0), (0.0, 0.0));
    }

    #[test]
    fn stable_steps_hold_the_contact_and_the_free_ones_do_not() {
        let x: State = [0.1, -0.2, 0.3, 0.15, 0.1, 0.2, 0.05, 0.1, -0.05];
        let u = [0.2, 0.5];
        let free = problem_in(false, MpcMode::Free);
        let stable = problem_in(false, MpcMode::Stable);
        let (f, s) = (free.step(&x, &u), stable.step(&x, &u));
        assert_eq!(f, free.model().rk4(&x, &u, free.dt(), free.substeps()));
        assert_eq!(&s[..ix::PHI], &f[..ix::PHI], "the robot moves alike");
        assert_eq!(&s[ix::PHI..], &[x[ix::PHI], x[ix::D], 0.0, 0.0]);
        assert_ne!(f[ix::PHI], x[ix::PHI]);
    }

    /// A stable solve from `x0` towards `goal`: its plan.
    fn stable_plan(x0: State, goal: [f64; 3]) -> (crate::Plan, (f64, f64)) {
        let mut config = Config::default();
        config.mpc.mode = MpcMode::Stable;
        config.mpc.stable_contact_mu = 0.3;
        config.mpc.deadline_ms = 5000.0;
        // The terminal cost alone, so the plan turns as hard as the band
        // lets it (a route would set the turn).
        config.mpc.routes = false;
        // The optimum, not a plan stopped at the cold-start budget.
        config.mpc.cold_iterations = 0;
        let mut c = crate::Controller::new(config).unwrap();
        let out = c.step(&x0, goal).unwrap();
        assert_eq!(out.source, crate::CommandSource::Plan, "{:?}", out.status);
        let s = 0.386 / 2.0 + 0.27;
        (out.plan, curvature_band(s, x0[ix::D], 0.3))
    }

    #[test]
    fn a_stable_plan_holds_phi_and_d_and_keeps_inside_the_curvature_band() {
        // Moving, the contact off-centre and turned a little; the goal
        // sideways, so the plan wants to turn as hard as it may.
        let x0: State = [0.0, 0.0, 0.0, 0.1, 0.0, 0.05, 0.1, 0.02, -0.01];
        let (plan, (lo, hi)) = stable_plan(x0, [0.5, 1.0, 0.0]);
        let mut hardest: f64 = 0.0;
        for (k, x) in plan.states.iter().enumerate().skip(1) {
            assert!(
                (x[ix::PHI] - x0[ix::PHI]).abs() < 1e-9,
                "φ{k} = {}",
                x[ix::PHI]
            );
            assert!((x[ix::D] - x0[ix::D]).abs() < 1e-9, "d{k} = {}", x[ix::D]);
            assert!(x[ix::PHI_DOT].abs() < 1e-9 && x[ix::D_DOT].abs() < 1e-9);
            let (v, omega) = (x[ix::V], x[ix::OMEGA]);
            assert!(
                omega <= hi * v + 1e-6,
                "ω{k} = {omega} > {hi} v = {}",
                hi * v
            );
            assert!(
                omega >= lo * v - 1e-6,
                "ω{k} = {omega} < {lo} v = {}",
                lo * v
            );
            if v > 0.05 {
                hardest = hardest.max(omega / v);
            }
        }
        // The bound is what limits the turn towards a goal to the left.
        assert!(
            hardest > 0.9 * hi,
            "turned at most {hardest}, band up to {hi}"
        );
        // The box moves rigidly with the robot: its pose relative to the
        // robot's is the same at every state.
        let rel = |k: usize| {
            let (r, o) = (plan.robot[k], plan.object[k]);
            let (sin, cos) = r[2].sin_cos();
            let (dx, dy) = (o[0] - r[0], o[1] - r[1]);
            [dx * cos + dy * sin, dy * cos - dx * sin, o[2] - r[2]]
        };
        for k in 1..plan.states.len() {
            for (a, b) in rel(k).iter().zip(rel(0)) {
                assert!((a - b).abs() < 1e-9);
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
