//! Time integration of the model under piecewise-constant controls: the fixed
//! RK4 step the OCP differentiates, and an adaptive Dormand–Prince 5(4)
//! integrator for accurate simulation.

use crate::Scalar;

use crate::dynamics::Model;
use crate::state::{Control, State, NU, NX};

fn axpy<T: Scalar>(x: &[T; NX], h: f64, k: &[T; NX]) -> [T; NX] {
    std::array::from_fn(|i| x[i] + k[i] * h)
}

/// Relative tolerance of [`Model::simulate`].
pub const SIMULATE_TOLERANCE: f64 = 1e-12;

impl Model {
    /// `substeps` classical RK4 steps over `dt` with `u` held constant.
    pub fn rk4<T: Scalar>(&self, x: &[T; NX], u: &[T; NU], dt: f64, substeps: usize) -> [T; NX] {
        self.rk4_recording(x, u, dt, substeps, |_| {})
    }

    /// [`Model::rk4`], handing `record` each substep's stage points
    /// `[x, x + h/2 k₁, x + h/2 k₂, x + h k₃]` in order: what the reverse
    /// sweep of the step ([`Model::rk4_vjp_stages`]) needs.
    pub fn rk4_recording<T: Scalar>(
        &self,
        x: &[T; NX],
        u: &[T; NU],
        dt: f64,
        substeps: usize,
        mut record: impl FnMut(&[[T; NX]; 4]),
    ) -> [T; NX] {
        let h = dt / substeps.max(1) as f64;
        let mut x = *x;
        for _ in 0..substeps.max(1) {
            let k1 = self.derivative(&x, u);
            let x2 = axpy(&x, h / 2.0, &k1);
            let k2 = self.derivative(&x2, u);
            let x3 = axpy(&x, h / 2.0, &k2);
            let k3 = self.derivative(&x3, u);
            let x4 = axpy(&x, h, &k3);
            let k4 = self.derivative(&x4, u);
            record(&[x, x2, x3, x4]);
            x = std::array::from_fn(|i| x[i] + (k1[i] + (k2[i] + k3[i]) * 2.0 + k4[i]) * (h / 6.0));
        }
        x
    }

    /// The plant under a velocity command: the robot's velocity loop
    /// applies the constant accelerations that reach `(v, ω)` at the end of
    /// the period (docs/model.md section 5), integrated with `substeps` RK4 steps.
    pub fn track_velocity(&self, x: &State, v: f64, omega: f64, dt: f64, substeps: usize) -> State {
        let u: Control = [(v - x[3]) / dt, (omega - x[4]) / dt];
        self.rk4(x, &u, dt, substeps)
    }

    /// The states after each of `controls`, each held for `dt`, integrated
    /// by [`Model::integrate`] to [`SIMULATE_TOLERANCE`]: what `Simulate`
    /// and `freepush-server simulate` answer.
    pub fn simulate(&self, x0: &State, controls: &[Control], dt: f64) -> Vec<State> {
        let mut x = *x0;
        controls
            .iter()
            .map(|u| {
                x = self.integrate(&x, u, dt, SIMULATE_TOLERANCE);
                x
            })
            .collect()
    }

    /// Integrates over `dt` with `u` held constant by adaptive Dormand–Prince
    /// 5(4), to a mixed tolerance `tol` per unit time. With `tol = 1e-12` the
    /// error is far below 1e-8 for every state the model allows.
    pub fn integrate(&self, x: &State, u: &Control, dt: f64, tol: f64) -> State {
        const A: [[f64; 6]; 6] = [
            [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
            [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
            [
                19372.0 / 6561.0,
                -25360.0 / 2187.0,
                64448.0 / 6561.0,
                -212.0 / 729.0,
                0.0,
                0.0,
            ],
            [
                9017.0 / 3168.0,
                -355.0 / 33.0,
                46732.0 / 5247.0,
                49.0 / 176.0,
                -5103.0 / 18656.0,
                0.0,
            ],
            [
                35.0 / 384.0,
                0.0,
                500.0 / 1113.0,
                125.0 / 192.0,
                -2187.0 / 6784.0,
                11.0 / 84.0,
            ],
        ];
        // 5th-order weights are the last row of A; E = b5 - b4.
        const E: [f64; 7] = [
            71.0 / 57600.0,
            0.0,
            -71.0 / 16695.0,
            71.0 / 1920.0,
            -17253.0 / 339200.0,
            22.0 / 525.0,
            -1.0 / 40.0,
        ];
        let mut x = *x;
        let mut t = 0.0;
        let mut h = (dt / 10.0).min(0.01);
        let mut k = [[0.0; NX]; 7];
        k[0] = self.f(&x, u);
        while t < dt {
            h = h.min(dt - t);
            for stage in 1..7 {
                let xs: State = std::array::from_fn(|i| {
                    x[i] + h * (0..stage).map(|j| A[stage - 1][j] * k[j][i]).sum::<f64>()
                });
                k[stage] = self.f(&xs, u);
            }
            let x5: State =
                std::array::from_fn(|i| x[i] + h * (0..6).map(|j| A[5][j] * k[j][i]).sum::<f64>());
            let err = (0..NX)
                .map(|i| {
                    let e = h * (0..7).map(|j| E[j] * k[j][i]).sum::<f64>();
                    e.abs() / (tol * (1.0 + x5[i].abs()))
                })
                .fold(0.0, f64::max);
            if err <= 1.0 || h < 1e-9 {
                t += h;
                x = x5;
                k[0] = k[6]; // first-same-as-last
            }
            let factor = if err == 0.0 {
                5.0
            } else {
                (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
            };
            h *= factor;
        }
        x
    }
}
