//! Exact derivatives of the discretised dynamics, the push force and the
//! object pose, by forward-mode dual numbers over the generic model code.
//!
//! The dynamics do not depend on the robot position `(x_r, y_r)` (only the
//! position integrates), so every derivative is taken with respect to the
//! nine *reduced* inputs `z = [θ_r, v_r, ω_r, φ, d, φ̇, ḋ, a_r, ξ_r]`; the
//! `(x_r, y_r)` columns of the step Jacobian are unit columns and their
//! second derivatives vanish. This keeps the second-order duals at 9×9.

use num_dual::Dual2SVec64;

use crate::scalar::{Dual, Scalar};

use crate::dynamics::Model;
use crate::state::{Control, State, NU, NX};

/// Number of reduced inputs.
pub const NZ: usize = 9;
/// Where each reduced input sits in the stacked vector `[x (9), u (2)]`.
pub const REDUCED: [usize; NZ] = [2, 3, 4, 5, 6, 7, 8, 9, 10];

/// Seeds duals: reduced inputs get unit derivatives, `x_r, y_r` none.
fn seed<D: Scalar>(x: &State, u: &Control, unit: impl Fn(f64, usize) -> D) -> ([D; NX], [D; NU]) {
    let xd = std::array::from_fn(|i| {
        if i < 2 {
            D::from(x[i])
        } else {
            unit(x[i], i - 2)
        }
    });
    let ud = std::array::from_fn(|i| unit(u[i], 7 + i));
    (xd, ud)
}

fn first(re: f64, i: usize) -> Dual<NZ> {
    Dual::variable(re, i)
}

fn second(re: f64, i: usize) -> Dual2SVec64<NZ> {
    Dual2SVec64::from_re(re).derivative(i)
}

fn gradient_of(d: &Dual<NZ>) -> [f64; NZ] {
    d.eps
}

fn hessian_of(d: &Dual2SVec64<NZ>) -> [[f64; NZ]; NZ] {
    let mut h = [[0.0; NZ]; NZ];
    if let Some(m) = d.v2.0.as_ref() {
        for (r, row) in h.iter_mut().enumerate() {
            for (c, e) in row.iter_mut().enumerate() {
                *e = m[(r, c)];
            }
        }
    }
    h
}

/// The step Jacobian from the first-order duals of `F(x, u)`.
fn jacobian_of(out: &[Dual<NZ>; NX]) -> StepJacobian {
    let mut jac = [[0.0; NX + NU]; NX];
    for (i, row) in jac.iter_mut().enumerate() {
        let g = gradient_of(&out[i]);
        for (k, &col) in REDUCED.iter().enumerate() {
            row[col] = g[k];
        }
    }
    jac[0][0] = 1.0;
    jac[1][1] = 1.0;
    StepJacobian {
        value: std::array::from_fn(|i| out[i].re),
        jac,
    }
}

/// The Hessian of `λᵀ F` from the adjoint `(x̄, ū)` evaluated in duals.
fn hessian_from_adjoint(xb: &[Dual<NZ>; NX], ub: &[Dual<NZ>; NU]) -> [[f64; NZ]; NZ] {
    let mut h = [[0.0; NZ]; NZ];
    for (a, row) in h.iter_mut().enumerate() {
        let g = if a < 7 { &xb[a + 2] } else { &ub[a - 7] };
        *row = gradient_of(g);
    }
    h
}

/// The point a [`StepTape`] was recorded at, to the bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct TapeKey {
    x: [u64; NX],
    u: [u64; NU],
    dt: u64,
}

impl TapeKey {
    fn new(x: &State, u: &Control, dt: f64) -> Self {
        Self {
            x: x.map(f64::to_bits),
            u: u.map(f64::to_bits),
            dt: dt.to_bits(),
        }
    }
}

/// The forward sweep of one RK4 interval in first-order duals (its stage
/// points), kept by [`Model::step_jacobian_taped`] so that the Hessian at
/// the same point ([`Model::step_hessian_taped`]) runs only the reverse
/// sweep: Ipopt asks for the Jacobian and then the Hessian at every
/// iterate, and the forward sweep was a fifth of the Hessian's cost.
#[derive(Debug, Clone, Default)]
pub struct StepTape {
    key: Option<TapeKey>,
    stages: Vec<[[Dual<NZ>; NX]; 4]>,
}

impl StepTape {
    /// Forgets the sweep: needed when the model's parameters change, which
    /// the tape's key does not see.
    pub fn clear(&mut self) {
        self.key = None;
        self.stages.clear();
    }
}

/// One RK4 interval `F(x, u)` and its Jacobian with respect to `[x, u]`.
#[derive(Debug, Clone, Copy)]
pub struct StepJacobian {
    pub value: State,
    /// `jac[i][j] = ∂F_i/∂[x, u]_j`.
    pub jac: [[f64; NX + NU]; NX],
}

impl Model {
    /// `F(x, u)` of [`Model::rk4`] with its exact Jacobian.
    pub fn step_jacobian(&self, x: &State, u: &Control, dt: f64, substeps: usize) -> StepJacobian {
        let (xd, ud) = seed(x, u, first);
        jacobian_of(&self.rk4(&xd, &ud, dt, substeps))
    }

    /// [`Model::step_jacobian`], keeping its forward sweep in `tape` for a
    /// [`Model::step_hessian_taped`] at the same point.
    pub fn step_jacobian_taped(
        &self,
        x: &State,
        u: &Control,
        dt: f64,
        substeps: usize,
        tape: &mut StepTape,
    ) -> StepJacobian {
        let (xd, ud) = seed(x, u, first);
        tape.stages.clear();
        let out = self.rk4_recording(&xd, &ud, dt, substeps, |s| tape.stages.push(*s));
        tape.key = Some(TapeKey::new(x, u, dt));
        jacobian_of(&out)
    }

    /// Hessian of `λᵀ F(x, u)` with respect to the reduced inputs, by
    /// forward-over-reverse: the hand-written adjoint of the step
    /// ([`Model::rk4_vjp`]) evaluated with first-order duals.
    pub fn step_hessian(
        &self,
        x: &State,
        u: &Control,
        dt: f64,
        substeps: usize,
        lambda: &[f64; NX],
    ) -> [[f64; NZ]; NZ] {
        self.step_hessian_taped(x, u, dt, substeps, lambda, &StepTape::default())
    }

    /// [`Model::step_hessian`], from the forward sweep that `tape` kept
    /// when it is of this point (`x`, `u` and `dt` the same to the bit; the
    /// model must not have changed since, see [`StepTape::clear`]); from
    /// scratch otherwise. The same numbers either way.
    pub fn step_hessian_taped(
        &self,
        x: &State,
        u: &Control,
        dt: f64,
        substeps: usize,
        lambda: &[f64; NX],
        tape: &StepTape,
    ) -> [[f64; NZ]; NZ] {
        let (xd, ud) = seed(x, u, first);
        let l = lambda.map(Dual::<NZ>::from);
        let taped =
            tape.key == Some(TapeKey::new(x, u, dt)) && tape.stages.len() == substeps.max(1);
        let (xb, ub) = if taped {
            self.rk4_vjp_stages(&tape.stages, &ud, dt, &l)
        } else {
            self.rk4_vjp(&xd, &ud, dt, substeps, &l)
        };
        hessian_from_adjoint(&xb, &ub)
    }

    /// The same Hessian by second-order duals through the step: simpler,
    /// several times slower; the reference the fast path is tested against.
    pub fn step_hessian_reference(
        &self,
        x: &State,
        u: &Control,
        dt: f64,
        substeps: usize,
        lambda: &[f64; NX],
    ) -> [[f64; NZ]; NZ] {
        let (xd, ud) = seed(x, u, second);
        let out = self.rk4(&xd, &ud, dt, substeps);
        let mut sum = Dual2SVec64::<NZ>::from_re(0.0);
        for (o, &l) in out.iter().zip(lambda) {
            if l != 0.0 {
                sum += *o * l;
            }
        }
        hessian_of(&sum)
    }

    /// Push force with its gradient with respect to the reduced inputs.
    pub fn push_force_gradient(&self, x: &State, u: &Control) -> (f64, [f64; NZ]) {
        let (xd, ud) = seed(x, u, first);
        let f = self.push_force(&xd, &ud);
        (f.re, gradient_of(&f))
    }

    /// Hessian of the push force with respect to the reduced inputs.
    pub fn push_force_hessian(&self, x: &State, u: &Control) -> [[f64; NZ]; NZ] {
        let (xd, ud) = seed(x, u, second);
        hessian_of(&self.push_force(&xd, &ud))
    }
}

/// Inputs of the object pose: `[x_r, y_r, θ_r, φ, d]` as state indices.
pub const POSE_INPUTS: [usize; 5] = [0, 1, 2, 5, 6];

/// Gradient of a scalar function of the object pose with respect to
/// [`POSE_INPUTS`], by first-order duals (what the objective gradient needs;
/// [`pose_function_derivatives`] adds the Hessian).
pub fn pose_function_gradient(
    model: &Model,
    x: &State,
    g: impl Fn([Dual<5>; 3]) -> Dual<5>,
) -> [f64; 5] {
    let mut xd = x.map(Dual::<5>::from);
    for (k, &i) in POSE_INPUTS.iter().enumerate() {
        xd[i] = Dual::variable(x[i], k);
    }
    g(model.object_pose(&xd)).eps
}

/// Value, gradient and Hessian of a scalar function of the object pose,
/// with respect to [`POSE_INPUTS`].
pub fn pose_function_derivatives(
    model: &Model,
    x: &State,
    g: impl Fn([Dual2SVec64<5>; 3]) -> Dual2SVec64<5>,
) -> (f64, [f64; 5], [[f64; 5]; 5]) {
    let mut xd = [Dual2SVec64::<5>::from_re(0.0); NX];
    for (i, xi) in x.iter().enumerate() {
        xd[i] = Dual2SVec64::from_re(*xi);
    }
    for (k, &i) in POSE_INPUTS.iter().enumerate() {
        xd[i] = Dual2SVec64::from_re(x[i]).derivative(k);
    }
    let r = g(model.object_pose(&xd));
    let mut grad = [0.0; 5];
    if let Some(v) = r.v1.0.as_ref() {
        grad.copy_from_slice(v.as_slice());
    }
    let mut hess = [[0.0; 5]; 5];
    if let Some(m) = r.v2.0.as_ref() {
        for (a, row) in hess.iter_mut().enumerate() {
            for (b, e) in row.iter_mut().enumerate() {
                *e = m[(a, b)];
            }
        }
    }
    (r.re, grad, hess)
}
