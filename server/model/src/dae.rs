//! The independent check of the contact dynamics: Newton–Euler equations of
//! the object with the push force as a Lagrange multiplier and the contact
//! constraint differentiated twice (docs/model.md section 4, paper eq. 4-7).
//!
//! This is deliberately written from scratch, not from the GCM code, so that
//! agreement between the two is evidence that both are right.

use nalgebra::{Matrix4, Vector4};

use crate::dynamics::Model;
use crate::params::{FrictionModel, GRAVITY};
use crate::state::{Control, State};

/// Solution of the saddle-point system.
#[derive(Debug, Clone, Copy)]
pub struct DaeSolution {
    /// `[φ̈, d̈]` converted from the object's world accelerations.
    pub qdd: [f64; 2],
    /// Object world accelerations `[ẍ_o, ÿ_o, θ̈_o]`.
    pub object_acceleration: [f64; 3],
    /// Push force along the face normal, N.
    pub push_force: f64,
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Solves the DAE form for the object accelerations and the push force.
/// Returns `None` if the 4×4 system is singular (it never is for valid
/// parameters).
pub fn solve(model: &Model, x: &State, u: &Control) -> Option<DaeSolution> {
    let [_, _, th, v, w, phi, d, phid, dd] = *x;
    let [a, xi] = *u;
    let obj = &model.object;
    let m = obj.mass;
    let inertia = obj.inertia();
    let s = obj.depth / 2.0 + model.robot.radius;

    let psi = th + phi;
    let psid = w + phid;
    let n = [psi.cos(), psi.sin()];
    let t = [-psi.sin(), psi.cos()];
    let vr = [v * th.cos(), v * th.sin()];
    let ar = [
        a * th.cos() - v * w * th.sin(),
        a * th.sin() + v * w * th.cos(),
    ];
    // p_o = p_r + s n - d t; e = p_r - p_o.
    let e = [-s * n[0] + d * t[0], -s * n[1] + d * t[1]];
    // ṅ = ψ̇ t, ṫ = -ψ̇ n.
    let vo = [
        vr[0] + s * psid * t[0] - dd * t[0] + d * psid * n[0],
        vr[1] + s * psid * t[1] - dd * t[1] + d * psid * n[1],
    ];
    let ed = [vr[0] - vo[0], vr[1] - vo[1]];

    // Friction wrench from the four corners.
    let fc = obj.mu * m * GRAVITY / 4.0;
    let mut wg = [0.0; 3];
    for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        let c = [
            sx * obj.depth / 2.0 * n[0] + sy * obj.width / 2.0 * t[0],
            sx * obj.depth / 2.0 * n[1] + sy * obj.width / 2.0 * t[1],
        ];
        let vc = [vo[0] - psid * c[1], vo[1] + psid * c[0]];
        let f = match obj.friction_model {
            FrictionModel::Tanh => {
                let k = obj.friction_steepness;
                [
                    -fc * (2.0 / (1.0 + (-k * vc[0]).exp()) - 1.0),
                    -fc * (2.0 / (1.0 + (-k * vc[1]).exp()) - 1.0),
                ]
            }
            FrictionModel::Isotropic => {
                let eps = 1.0 / obj.friction_steepness;
                let norm = (dot(vc, vc) + eps * eps).sqrt();
                [-fc * vc[0] / norm, -fc * vc[1] / norm]
            }
        };
        wg[0] += f[0];
        wg[1] += f[1];
        wg[2] += c[0] * f[1] - c[1] * f[0];
    }

    // Contact friction: the robot's rim point at the contact moves at
    // v_r + ω_r r_r t, the object's material point there at
    // v_o + ψ̇ × (-W/2 n + d t); the friction on the object is c f_n t, c
    // the smoothed coefficient of their slip along t.
    let cp = [
        -obj.depth / 2.0 * n[0] + d * t[0],
        -obj.depth / 2.0 * n[1] + d * t[1],
    ];
    let rim = [
        vr[0] + w * model.robot.radius * t[0],
        vr[1] + w * model.robot.radius * t[1],
    ];
    let point = [vo[0] - psid * cp[1], vo[1] + psid * cp[0]];
    let slip = dot(t, [rim[0] - point[0], rim[1] - point[1]]);
    let c = obj.contact_mu * (2.0 / (1.0 + (-obj.contact_steepness * slip).exp()) - 1.0);

    // Unknowns [ẍ_o, ÿ_o, ψ̈, f_n]. The contact point is -W/2 n + d t from the
    // centre, so the push force's moment is (d t × n) f_n = -d f_n, and the
    // friction's (-W/2 n × t) c f_n = -W/2 c f_n.
    #[rustfmt::skip]
    let k = Matrix4::new(
        m, 0.0, 0.0, -(n[0] + c * t[0]),
        0.0, m, 0.0, -(n[1] + c * t[1]),
        0.0, 0.0, inertia, d + c * obj.depth / 2.0,
        -n[0], -n[1], dot(t, e), 0.0,
    );
    // n·ë + 2ψ̇ t·ė + ψ̈ t·e - ψ̇² n·e = 0, with ë = p̈_r - p̈_o.
    let rhs = Vector4::new(
        wg[0],
        wg[1],
        wg[2],
        -dot(n, ar) - 2.0 * psid * dot(t, ed) + psid * psid * dot(n, e),
    );
    let sol = k.lu().solve(&rhs)?;
    let (ao, psidd, fn_) = ([sol[0], sol[1]], sol[2], sol[3]);
    // d = t·e, differentiated twice.
    let edd = [ar[0] - ao[0], ar[1] - ao[1]];
    let d_dd = -psidd * dot(n, e) - psid * psid * dot(t, e) - 2.0 * psid * dot(n, ed) + dot(t, edd);
    Some(DaeSolution {
        qdd: [psidd - xi, d_dd],
        object_acceleration: [ao[0], ao[1], psidd],
        push_force: fn_,
    })
}
