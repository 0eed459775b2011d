//! The free-pushing dynamics in generalized coordinates (docs/model.md section 4),
//! written once, generic over the scalar type, so that the same code gives
//! values (`f64`) and exact first and second derivatives (`num-dual` types).
//!
//! Beyond the paper, the contact may have friction (`ObjectParams::contact_mu`,
//! default 0, the paper's frictionless contact). The robot's rim at the
//! contact slides along the face at `v_slip = ḋ - r_r φ̇` relative to the
//! object (its centre moves at ḋ along the face, and it turns at -φ̇
//! relative to the object), and drags the object along the face tangent `t`
//! with `c f_n`, `c = μ_c tanh(k_c v_slip / 2)`. That force does virtual
//! work along `q`: `J_qᵀ [t; (-W_o/2 n + d t) × t] = [r_r, -1]`, so the GCM
//! becomes `(J_qᵀ M_o J_q) q̈ = J_qᵀ (w_g - M_o b) + c f_n [r_r, -1]`, and
//! as `f_n = n · (m_o P̈ - w_g) = m_o d φ̈ + f₀` (`t ⟂ n`) is linear in q̈,
//! it is still a 2×2 solve, with determinant `m_o (m_o d² + c m_o d W_o/2 +
//! I_o)`. That stays positive for every `d` while `m_o μ_c² W_o² / 16 <
//! I_o` (`ObjectParams::validate` asks for a margin of 2); beyond it the
//! contact would jam. The DAE form (`dae`) applies `f_n (n + c t)` at the
//! contact point and computes the slip from the world velocities of the
//! two material points, so the tests check this derivation too.

use crate::Scalar;

use crate::params::{FrictionModel, ObjectParams, RobotParams, GRAVITY};
use crate::state::{Control, State, NU, NX};

/// Robot and object parameters with the derived constants the equations use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    pub robot: RobotParams,
    pub object: ObjectParams,
    /// Distance from the robot centre to the object centre along the face
    /// normal: `s = depth/2 + radius`.
    pub s: f64,
    inertia: f64,
    /// Normal load per corner times μ: `μ m g / 4`.
    corner_friction: f64,
}

/// Object pose and velocity in the world frame, `[x, y, θ]`.
pub type Pose = [f64; 3];

impl Model {
    pub fn new(robot: RobotParams, object: ObjectParams) -> Self {
        Self {
            robot,
            object,
            s: object.depth / 2.0 + robot.radius,
            inertia: object.inertia(),
            corner_friction: object.mu * object.mass * GRAVITY / 4.0,
        }
    }

    crate::simd::dispatch! {
        /// State derivative `ẋ = f(x, u)`.
        pub fn derivative / derivative_avx2 = derivative_inlined<T>(x: &[T; NX], u: &[T; NU]) -> [T; NX]
    }

    /// [`Model::derivative`], to be inlined into its vectorised copy ([`crate::simd`]).
    #[inline(always)]
    fn derivative_inlined<T: Scalar>(&self, x: &[T; NX], u: &[T; NU]) -> [T; NX] {
        let k = self.kinematics(x, u);
        let (qdd, _) = self.solve_contact(&k);
        let (sin_th, cos_th) = x[2].sin_cos();
        [
            x[3] * cos_th,
            x[3] * sin_th,
            x[4],
            u[0],
            u[1],
            x[7],
            x[8],
            qdd[0],
            qdd[1],
        ]
    }

    /// `[φ̈, d̈]` from the generalized-coordinate model (GCM).
    pub fn contact_accelerations<T: Scalar>(&self, x: &[T; NX], u: &[T; NU]) -> [T; 2] {
        self.solve_contact(&self.kinematics(x, u)).0
    }

    /// Push (normal) force on the object, N: `n · (m p̈_o - w_g,xy)`.
    /// Non-negative when the contact can stay closed.
    pub fn push_force<T: Scalar>(&self, x: &[T; NX], u: &[T; NU]) -> T {
        let k = self.kinematics(x, u);
        let (qdd, friction) = self.solve_contact(&k);
        let m = self.object.mass;
        // p̈_o = b + J_q q̈
        let ax = k.b[0] + k.src[0] * qdd[0] + k.sin_psi * qdd[1];
        let ay = k.b[1] + k.src[1] * qdd[0] - k.cos_psi * qdd[1];
        k.cos_psi * (ax * m - friction[0]) + k.sin_psi * (ay * m - friction[1])
    }

    /// Object pose `[x_o, y_o, θ_o]` in the world frame.
    pub fn object_pose<T: Scalar>(&self, x: &[T; NX]) -> [T; 3] {
        let psi = x[2] + x[5];
        let (sin_psi, cos_psi) = psi.sin_cos();
        let d = x[6];
        // p_o = p_r + R(ψ) [s, -d]
        [
            x[0] + cos_psi * self.s + sin_psi * d,
            x[1] + sin_psi * self.s - cos_psi * d,
            psi,
        ]
    }

    /// Object velocity `[ẋ_o, ẏ_o, θ̇_o]` in the world frame.
    pub fn object_velocity<T: Scalar>(&self, x: &[T; NX]) -> [T; 3] {
        let (sin_th, cos_th) = x[2].sin_cos();
        let psi = x[2] + x[5];
        let (sin_psi, cos_psi) = psi.sin_cos();
        let psi_dot = x[4] + x[7];
        let (d, dd) = (x[6], x[8]);
        let rc = [
            cos_psi * self.s + sin_psi * d,
            sin_psi * self.s - cos_psi * d,
        ];
        [
            x[3] * cos_th - psi_dot * rc[1] + sin_psi * dd,
            x[3] * sin_th + psi_dot * rc[0] - cos_psi * dd,
            psi_dot,
        ]
    }

    /// Velocities, accelerations without `q̈`, and the contact Jacobian columns
    /// that every quantity of the contact model needs.
    #[inline(always)]
    fn kinematics<T: Scalar>(&self, x: &[T; NX], u: &[T; NU]) -> Kinematics<T> {
        let (th, v, w, phi, d, phid, dd) = (x[2], x[3], x[4], x[5], x[6], x[7], x[8]);
        let (a, xi) = (u[0], u[1]);
        let (sin_th, cos_th) = th.sin_cos();
        let (sin_psi, cos_psi) = (th + phi).sin_cos();
        let psi_dot = w + phid;
        let s = self.s;
        // R(ψ) c with c = [s, -d]: object centre relative to the robot centre.
        let rc = [cos_psi * s + sin_psi * d, sin_psi * s - cos_psi * d];
        // S R c, S = [[0, -1], [1, 0]]: the φ column of J_q (position part).
        let src = [-rc[1], rc[0]];
        // Object centre velocity: ṗ_r + ψ̇ S R c + R ċ, ċ = [0, -ḋ].
        let vo = [
            v * cos_th + psi_dot * src[0] + sin_psi * dd,
            v * sin_th + psi_dot * src[1] - cos_psi * dd,
        ];
        // b = P̈ at q̈ = 0: p̈_r + ξ S R c - ψ̇² R c + 2 ψ̇ S R ċ.
        let vw = v * w;
        let pw2 = psi_dot * psi_dot;
        let two_pd_dd = psi_dot * dd * 2.0;
        let b = [
            a * cos_th - vw * sin_th + xi * src[0] - pw2 * rc[0] + two_pd_dd * cos_psi,
            a * sin_th + vw * cos_th + xi * src[1] - pw2 * rc[1] + two_pd_dd * sin_psi,
        ];
        // The robot's rim slides along the face at `ḋ - r_r φ̇` relative to
        // the object (its centre moves at ḋ along the face, and it turns at
        // -φ̇ relative to the object).
        let slip_friction = (self.object.contact_mu != 0.0).then(|| {
            let slip = dd - phid * self.robot.radius;
            (slip * (self.object.contact_steepness / 2.0)).tanh() * self.object.contact_mu
        });
        Kinematics {
            d,
            xi,
            slip_friction,
            sin_psi,
            cos_psi,
            psi_dot,
            src,
            vo,
            b,
        }
    }

    /// Ground friction wrench `[f_x, f_y, τ]` on the object (docs/model.md section 3).
    #[inline(always)]
    fn friction<T: Scalar>(&self, k: &Kinematics<T>) -> [T; 3] {
        let hw = self.object.depth / 2.0;
        let hl = self.object.width / 2.0;
        let steep = self.object.friction_steepness;
        let mut wrench = [T::zero(); 3];
        for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            // Corner offset from the object centre in the world frame.
            let cx = k.cos_psi * (sx * hw) - k.sin_psi * (sy * hl);
            let cy = k.sin_psi * (sx * hw) + k.cos_psi * (sy * hl);
            let vx = k.vo[0] - k.psi_dot * cy;
            let vy = k.vo[1] + k.psi_dot * cx;
            let (fx, fy) = match self.object.friction_model {
                FrictionModel::Tanh => (
                    (vx * (steep / 2.0)).tanh() * (-self.corner_friction),
                    (vy * (steep / 2.0)).tanh() * (-self.corner_friction),
                ),
                FrictionModel::Isotropic => {
                    let eps = 1.0 / steep;
                    let scale =
                        (vx * vx + vy * vy + eps * eps).sqrt().recip() * (-self.corner_friction);
                    (vx * scale, vy * scale)
                }
            };
            wrench[0] += fx;
            wrench[1] += fy;
            wrench[2] += cx * fy - cy * fx;
        }
        wrench
    }

    /// Solves `(J_qᵀ M J_q) q̈ = J_qᵀ (w_g + w_c - M b)`, `w_c` the contact
    /// friction's wrench; returns `q̈` and the ground friction wrench.
    #[inline(always)]
    fn solve_contact<T: Scalar>(&self, k: &Kinematics<T>) -> ([T; 2], [T; 3]) {
        let m = self.object.mass;
        let i = self.inertia;
        let s = self.s;
        let w = self.friction(k);
        let g = [w[0] - k.b[0] * m, w[1] - k.b[1] * m, w[2] - k.xi * i];
        // J_q columns: φ → [S R c, 1], d → [sin ψ, -cos ψ, 0].
        let r1 = k.src[0] * g[0] + k.src[1] * g[1] + g[2];
        let r2 = k.sin_psi * g[0] - k.cos_psi * g[1];
        // J_qᵀ M J_q = [[m (s² + d²) + I, -m s], [-m s, m]], det = m² d² + m I.
        let d2 = k.d * k.d;
        let a11 = (d2 + s * s) * m + i;
        let det = d2 * (m * m) + m * i;
        let Some(c) = k.slip_friction else {
            let inv_det = det.recip();
            let phi_dd = (r1 * m + r2 * (m * s)) * inv_det;
            let d_dd = (r1 * (m * s) + r2 * a11) * inv_det;
            return ([phi_dd, d_dd], w);
        };
        // Contact friction (module docs): `c f_n` along the face,
        // `c = μ_c tanh(k_c v_slip / 2)`, with `f_n = m d φ̈ + f₀` linear in
        // q̈; its generalized force is `c f_n [r_r, -1]`.
        let f0 = k.cos_psi * (k.b[0] * m - w[0]) + k.sin_psi * (k.b[1] * m - w[1]);
        let rr = self.robot.radius;
        let r1 = r1 + c * f0 * rr;
        let r2 = r2 - c * f0;
        let cmd = c * k.d * m;
        let inv_det = (det + cmd * (m * self.object.depth / 2.0)).recip();
        let phi_dd = (r1 * m + r2 * (m * s)) * inv_det;
        let d_dd = (r1 * (-cmd + m * s) + r2 * (a11 - cmd * rr)) * inv_det;
        ([phi_dd, d_dd], w)
    }

    /// The robot's and the object's pose `(p_r, p_o)` from a state.
    pub fn poses(&self, x: &State) -> (Pose, Pose) {
        ([x[0], x[1], x[2]], self.object_pose(x))
    }

    /// Convenience: `f(x, u)` on plain numbers.
    pub fn f(&self, x: &State, u: &Control) -> State {
        self.derivative(x, u)
    }
}

struct Kinematics<T> {
    d: T,
    xi: T,
    /// `μ_c tanh(k_c v_slip / 2)`: the contact friction per unit push
    /// force (`None` without contact friction).
    slip_friction: Option<T>,
    sin_psi: T,
    cos_psi: T,
    psi_dot: T,
    src: [T; 2],
    vo: [T; 2],
    b: [T; 2],
}
