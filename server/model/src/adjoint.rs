//! Hand-written reverse mode (vector–Jacobian products) of the dynamics and
//! of the RK4 step. Evaluated with forward-mode duals, the gradient of
//! `λᵀ F` gives the Hessian of `λᵀ F` (forward-over-reverse) about eight
//! times cheaper than propagating second-order duals through the step,
//! which is what makes the exact-Hessian OCP fast. The tests check it
//! against the second-order dual Hessian and finite differences.

use crate::dynamics::Model;
use crate::params::FrictionModel;
use crate::state::{NU, NX};
use crate::Scalar;

impl Model {
    crate::simd::dispatch! {
        /// `f(x, u)` and the products `μᵀ ∂f/∂x`, `μᵀ ∂f/∂u`.
        pub fn derivative_vjp / derivative_vjp_avx2 = derivative_vjp_inlined<T>(
            x: &[T; NX],
            u: &[T; NU],
            mu: &[T; NX]
        ) -> ([T; NX], [T; NX], [T; NU])
    }

    /// [`Model::derivative_vjp`], to be inlined into its vectorised copy ([`crate::simd`]).
    #[allow(clippy::type_complexity)]
    #[inline(always)]
    fn derivative_vjp_inlined<T: Scalar>(
        &self,
        x: &[T; NX],
        u: &[T; NU],
        mu: &[T; NX],
    ) -> ([T; NX], [T; NX], [T; NU]) {
        let z = T::zero();
        let (th, v, w, phi, d, phid, dd) = (x[2], x[3], x[4], x[5], x[6], x[7], x[8]);
        let (a, xi) = (u[0], u[1]);
        let m = self.object.mass;
        let inertia = self.object.inertia();
        let s = self.s;
        let c_fric = self.object.mu * m * crate::params::GRAVITY / 4.0;
        let hw = self.object.depth / 2.0;
        let hl = self.object.width / 2.0;
        let steep = self.object.friction_steepness;

        // ---- forward ----
        let (st, ct) = th.sin_cos();
        let (sp, cp) = (th + phi).sin_cos();
        let pd = w + phid;
        let rc0 = cp * s + sp * d;
        let rc1 = sp * s - cp * d;
        let (src0, src1) = (-rc1, rc0);
        let vo0 = v * ct + pd * src0 + sp * dd;
        let vo1 = v * st + pd * src1 - cp * dd;
        let vw = v * w;
        let pw2 = pd * pd;
        let tpd = pd * dd * 2.0;
        let b0 = a * ct - vw * st + xi * src0 - pw2 * rc0 + tpd * cp;
        let b1 = a * st + vw * ct + xi * src1 - pw2 * rc1 + tpd * sp;
        // Corners: offsets, velocities, forces.
        const SIGNS: [(f64, f64); 4] = [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)];
        // Built in place: a zero-filled array of duals first was a memset
        // of 2.5 kB a call, 2.7 % of a closed-loop run's instructions; built
        // by `array::from_fn`, each corner was copied into it by memcpy.
        let corner_at = |i: usize| -> [T; 8] {
            // cx, cy, vx, vy, fx, fy, tanh x, tanh y
            let (sx, sy) = SIGNS[i];
            let (hx, hy) = (sx * hw, sy * hl);
            let cx = cp * hx - sp * hy;
            let cy = sp * hx + cp * hy;
            let vx = vo0 - pd * cy;
            let vy = vo1 + pd * cx;
            let (tx, ty) = ((vx * (steep / 2.0)).tanh(), (vy * (steep / 2.0)).tanh());
            let (fx, fy) = match self.object.friction_model {
                FrictionModel::Tanh => (tx * (-c_fric), ty * (-c_fric)),
                FrictionModel::Isotropic => {
                    let eps = 1.0 / steep;
                    let inv = (vx * vx + vy * vy + eps * eps).sqrt().recip() * (-c_fric);
                    (vx * inv, vy * inv)
                }
            };
            [cx, cy, vx, vy, fx, fy, tx, ty]
        };
        let corner: [[T; 8]; 4] = [corner_at(0), corner_at(1), corner_at(2), corner_at(3)];
        let (mut w0, mut w1, mut w2) = (z, z, z);
        for &[cx, cy, _, _, fx, fy, _, _] in &corner {
            w0 += fx;
            w1 += fy;
            w2 += cx * fy - cy * fx;
        }
        let g0 = w0 - b0 * m;
        let g1 = w1 - b1 * m;
        let g2 = w2 - xi * inertia;
        let r1 = src0 * g0 + src1 * g1 + g2;
        let r2 = sp * g0 - cp * g1;
        let d2 = d * d;
        let a11 = (d2 + s * s) * m + inertia;
        // Contact friction (see `Model::solve_contact`): `c` per unit push
        // force, `f0` the push force at φ̈ = 0, and r1, r2 and det with
        // their terms. Without it, the frictionless solve alone.
        let rr = self.robot.radius;
        let (mu_c, k_c) = (self.object.contact_mu, self.object.contact_steepness / 2.0);
        let friction = (mu_c != 0.0).then(|| {
            let sig = ((dd - phid * rr) * k_c).tanh();
            let f0 = cp * (b0 * m - w0) + sp * (b1 * m - w1);
            let c = sig * mu_c;
            let cmd = c * d * m;
            ContactFriction {
                sig,
                c,
                f0,
                r1: r1 + c * f0 * rr,
                r2: r2 - c * f0,
                cmd,
                a1: -cmd + m * s,
                a2: a11 - cmd * rr,
            }
        });
        let (idet, qa, qb) = match &friction {
            None => {
                let idet = (d2 * (m * m) + m * inertia).recip();
                let qa = (r1 * m + r2 * (m * s)) * idet;
                let qb = (r1 * (m * s) + r2 * a11) * idet;
                (idet, qa, qb)
            }
            Some(f) => {
                let idet = (d2 * (m * m) + m * inertia + f.cmd * (m * hw)).recip();
                let qa = (f.r1 * m + f.r2 * (m * s)) * idet;
                let qb = (f.r1 * f.a1 + f.r2 * f.a2) * idet;
                (idet, qa, qb)
            }
        };
        let f = [v * ct, v * st, w, a, xi, phid, dd, qa, qb];

        // ---- reverse ----
        let (mut th_b, mut v_b, mut w_b, mut phi_b, mut d_b) = (z, z, z, z, z);
        let (mut phid_b, mut dd_b, mut a_b, mut xi_b) = (mu[5], mu[6], mu[3], mu[4]);
        w_b += mu[2];
        th_b += mu[1] * v * ct - mu[0] * v * st;
        v_b += mu[0] * ct + mu[1] * st;
        let (qa_b, qb_b) = (mu[7], mu[8]);
        let (mut sp_b, mut cp_b, mut st_b, mut ct_b) = (z, z, z, z);
        // a11 = (d² + s²) m + I, det = m² d² + m I (+ cmd m hw with contact
        // friction), idet = 1/det.
        let (r1_b, r2_b, friction_b) = match &friction {
            None => {
                let idet_b = qa_b * (r1 * m + r2 * (m * s)) + qb_b * (r1 * (m * s) + r2 * a11);
                let r1_b = (qa_b * m + qb_b * (m * s)) * idet;
                let r2_b = (qa_b * (m * s) + qb_b * a11) * idet;
                let d2_b = qb_b * r2 * idet * m - idet_b * idet * idet * (m * m);
                d_b += d * d2_b * 2.0;
                (r1_b, r2_b, None)
            }
            Some(f) => {
                let idet_b =
                    qa_b * (f.r1 * m + f.r2 * (m * s)) + qb_b * (f.r1 * f.a1 + f.r2 * f.a2);
                // The adjoints of the friction's r1 and r2 are those of the
                // frictionless ones (r1 += c f0 r_r, r2 -= c f0).
                let r1_b = (qa_b * m + qb_b * f.a1) * idet;
                let r2_b = (qa_b * (m * s) + qb_b * f.a2) * idet;
                let det_b = -idet_b * idet * idet;
                let d2_b = qb_b * f.r2 * idet * m + det_b * (m * m);
                d_b += d * d2_b * 2.0;
                // cmd = c m d; c = μ_c tanh(k_c (ḋ - r_r φ̇)); f0 = n · (m b - w).
                let cmd_b = det_b * (m * hw) - qb_b * (f.r1 + f.r2 * rr) * idet;
                d_b += cmd_b * f.c * m;
                let c_b = cmd_b * d * m + (r1_b * rr - r2_b) * f.f0;
                let f0_b = (r1_b * rr - r2_b) * f.c;
                cp_b += f0_b * (b0 * m - w0);
                sp_b += f0_b * (b1 * m - w1);
                let slip_b = c_b * ((f.sig * f.sig * -1.0 + 1.0) * (mu_c * k_c));
                dd_b += slip_b;
                phid_b -= slip_b * rr;
                // The friction's share of the adjoints of b and w.
                (r1_b, r2_b, Some((f0_b * cp, f0_b * sp)))
            }
        };
        let (mut src0_b, mut src1_b) = (r1_b * g0, r1_b * g1);
        let g0_b = r1_b * src0 + r2_b * sp;
        let g1_b = r1_b * src1 - r2_b * cp;
        let g2_b = r1_b;
        sp_b += r2_b * g0;
        cp_b -= r2_b * g1;
        let (mut w0_b, mut w1_b, w2_b) = (g0_b, g1_b, g2_b);
        let mut b0_b = g0_b * (-m);
        let mut b1_b = g1_b * (-m);
        if let Some((f0_cp, f0_sp)) = friction_b {
            // f0 = cp (m b0 - w0) + sp (m b1 - w1).
            b0_b += f0_cp * m;
            b1_b += f0_sp * m;
            w0_b -= f0_cp;
            w1_b -= f0_sp;
        }
        xi_b -= g2_b * inertia;
        let (mut vo0_b, mut vo1_b, mut pd_b) = (z, z, z);
        for (c, &(sx, sy)) in corner.iter().zip(SIGNS.iter()) {
            let [cx, cy, vx, vy, fx, fy, tx, ty] = *c;
            let (hx, hy) = (sx * hw, sy * hl);
            let fx_b = w0_b - cy * w2_b;
            let fy_b = w1_b + cx * w2_b;
            let mut cx_b = fy * w2_b;
            let mut cy_b = -fx * w2_b;
            let (vx_b, vy_b) = match self.object.friction_model {
                FrictionModel::Tanh => {
                    let k = steep / 2.0;
                    // f = -C tanh(k v): df/dv = -C k (1 - tanh²).
                    let dfx = (tx * tx - 1.0) * (c_fric * k);
                    let dfy = (ty * ty - 1.0) * (c_fric * k);
                    (fx_b * dfx, fy_b * dfy)
                }
                FrictionModel::Isotropic => {
                    let eps = 1.0 / steep;
                    let n2 = vx * vx + vy * vy + eps * eps;
                    let inv = n2.sqrt().recip();
                    let inv3 = inv * inv * inv;
                    let c = -c_fric;
                    let dxx = (inv - vx * vx * inv3) * c;
                    let dyy = (inv - vy * vy * inv3) * c;
                    let dxy = vx * vy * inv3 * (-c);
                    (fx_b * dxx + fy_b * dxy, fx_b * dxy + fy_b * dyy)
                }
            };
            vo0_b += vx_b;
            pd_b -= cy * vx_b;
            cy_b -= pd * vx_b;
            vo1_b += vy_b;
            pd_b += cx * vy_b;
            cx_b += pd * vy_b;
            cp_b += cx_b * hx + cy_b * hy;
            sp_b += cy_b * hx - cx_b * hy;
        }
        // b0, b1
        a_b += b0_b * ct + b1_b * st;
        ct_b += b0_b * a + b1_b * vw;
        st_b += b1_b * a - b0_b * vw;
        let vw_b = b1_b * ct - b0_b * st;
        xi_b += b0_b * src0 + b1_b * src1;
        src0_b += b0_b * xi;
        src1_b += b1_b * xi;
        let pw2_b = -(b0_b * rc0 + b1_b * rc1);
        let (mut rc0_b, mut rc1_b) = (-b0_b * pw2, -b1_b * pw2);
        let tpd_b = b0_b * cp + b1_b * sp;
        cp_b += b0_b * tpd;
        sp_b += b1_b * tpd;
        pd_b += (dd * tpd_b + pd * pw2_b) * 2.0;
        dd_b += pd * tpd_b * 2.0;
        v_b += w * vw_b;
        w_b += v * vw_b;
        // vo0, vo1
        v_b += vo0_b * ct + vo1_b * st;
        ct_b += vo0_b * v;
        st_b += vo1_b * v;
        pd_b += vo0_b * src0 + vo1_b * src1;
        src0_b += vo0_b * pd;
        src1_b += vo1_b * pd;
        sp_b += vo0_b * dd;
        cp_b -= vo1_b * dd;
        dd_b += vo0_b * sp - vo1_b * cp;
        // src = [-rc1, rc0]
        rc1_b -= src0_b;
        rc0_b += src1_b;
        cp_b += rc0_b * s - rc1_b * d;
        sp_b += rc0_b * d + rc1_b * s;
        d_b += rc0_b * sp - rc1_b * cp;
        w_b += pd_b;
        phid_b += pd_b;
        let psi_b = sp_b * cp - cp_b * sp;
        th_b += psi_b + st_b * ct - ct_b * st;
        phi_b += psi_b;

        (
            f,
            [z, z, th_b, v_b, w_b, phi_b, d_b, phid_b, dd_b],
            [a_b, xi_b],
        )
    }

    /// `μ ↦ (μᵀ ∂F/∂x, μᵀ ∂F/∂u)` for one RK4 interval of [`Model::rk4`].
    pub fn rk4_vjp<T: Scalar>(
        &self,
        x: &[T; NX],
        u: &[T; NU],
        dt: f64,
        substeps: usize,
        lambda: &[T; NX],
    ) -> ([T; NX], [T; NU]) {
        // Forward sweep: every substep's stage points.
        let mut stages = Vec::with_capacity(substeps.max(1));
        self.rk4_recording(x, u, dt, substeps, |s| stages.push(*s));
        self.rk4_vjp_stages(&stages, u, dt, lambda)
    }

    /// The reverse sweep of [`Model::rk4_vjp`] from the stage points of the
    /// forward sweep, one `[x, x + h/2 k₁, x + h/2 k₂, x + h k₃]` per
    /// substep in order ([`Model::rk4_recording`]); `dt` the whole
    /// interval.
    pub fn rk4_vjp_stages<T: Scalar>(
        &self,
        stages: &[[[T; NX]; 4]],
        u: &[T; NU],
        dt: f64,
        lambda: &[T; NX],
    ) -> ([T; NX], [T; NU]) {
        let h = dt / stages.len().max(1) as f64;
        let mut x_b = *lambda;
        let mut u_b = [T::zero(); NU];
        for [x0, x2, x3, x4] in stages.iter().rev() {
            let scale = |c: f64| -> [T; NX] { std::array::from_fn(|i| x_b[i] * c) };
            let (mut k1_b, mut k2_b, mut k3_b) = (scale(h / 6.0), scale(h / 3.0), scale(h / 3.0));
            let k4_b = scale(h / 6.0);
            let mut acc = x_b;
            let mut stage = |xi: &[T; NX], kb: &[T; NX], acc: &mut [T; NX]| -> [T; NX] {
                let (_, xb, ub) = self.derivative_vjp(xi, u, kb);
                for i in 0..NX {
                    acc[i] += xb[i];
                }
                u_b[0] += ub[0];
                u_b[1] += ub[1];
                xb
            };
            let x4_b = stage(x4, &k4_b, &mut acc);
            for i in 0..NX {
                k3_b[i] += x4_b[i] * h;
            }
            let x3_b = stage(x3, &k3_b, &mut acc);
            for i in 0..NX {
                k2_b[i] += x3_b[i] * (h / 2.0);
            }
            let x2_b = stage(x2, &k2_b, &mut acc);
            for i in 0..NX {
                k1_b[i] += x2_b[i] * (h / 2.0);
            }
            stage(x0, &k1_b, &mut acc);
            x_b = acc;
        }
        (x_b, u_b)
    }
}

/// The forward values of the contact friction's terms in
/// [`Model::derivative_vjp`], kept for its reverse sweep.
struct ContactFriction<T> {
    sig: T,
    c: T,
    f0: T,
    r1: T,
    r2: T,
    cmd: T,
    a1: T,
    a2: T,
}
