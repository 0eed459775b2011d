//! Hock-Schittkowski 71 with knobs for the tests.
#![allow(dead_code)]

use freepush_ipopt::Problem;
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

/// Number of objective evaluations running right now, over all threads (see `probe_overlap`).
pub static OBJECTIVES_RUNNING: AtomicUsize = AtomicUsize::new(0);

pub const X_STAR: [f64; 4] = [1.0, 4.742_999_63, 3.821_149_98, 1.379_408_29];
pub const F_STAR: f64 = 17.014_017_3;

/// Which callback should panic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PanicIn {
    Bounds,
    InitialPoint,
    Objective,
    Gradient,
    Constraints,
    Jacobian,
    Hessian,
}

pub struct Hs71 {
    /// Lower bound of x1 x2 x3 x4 (25 in HS71).
    pub prod_lb: f64,
    /// Right-hand side of sum x_i^2 (40 in HS71).
    pub sum_sq: f64,
    pub x_lower: [f64; 4],
    pub x_upper: [f64; 4],
    pub panic_in: Option<PanicIn>,
    /// Sleep in every objective evaluation (for the deadline test).
    pub eval_sleep: Duration,
    /// Make every objective evaluation fail (return None).
    pub objective_fails: bool,
    /// Panic if another solver's objective evaluation runs at the same time.
    pub probe_overlap: bool,
    pub hessian_evals: usize,
    pub hessian_structure_calls: Cell<usize>,
}

impl Default for Hs71 {
    fn default() -> Self {
        Hs71 {
            prod_lb: 25.0,
            sum_sq: 40.0,
            x_lower: [1.0; 4],
            x_upper: [5.0; 4],
            panic_in: None,
            eval_sleep: Duration::ZERO,
            objective_fails: false,
            probe_overlap: false,
            hessian_evals: 0,
            hessian_structure_calls: Cell::new(0),
        }
    }
}

impl Hs71 {
    fn maybe_panic(&self, here: PanicIn) {
        if self.panic_in == Some(here) {
            panic!("test panic in {here:?}");
        }
    }
}

impl Problem for Hs71 {
    fn num_variables(&self) -> usize {
        4
    }
    fn num_constraints(&self) -> usize {
        2
    }
    fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        self.maybe_panic(PanicIn::Bounds);
        lower.copy_from_slice(&self.x_lower);
        upper.copy_from_slice(&self.x_upper);
    }
    fn constraint_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower.copy_from_slice(&[self.prod_lb, self.sum_sq]);
        upper.copy_from_slice(&[f64::INFINITY, self.sum_sq]);
    }
    fn initial_point(&self, x: &mut [f64]) {
        self.maybe_panic(PanicIn::InitialPoint);
        x.copy_from_slice(&[1.0, 5.0, 5.0, 1.0]);
    }
    fn objective(&mut self, x: &[f64], _new_x: bool) -> Option<f64> {
        self.maybe_panic(PanicIn::Objective);
        if !self.eval_sleep.is_zero() {
            std::thread::sleep(self.eval_sleep);
        }
        if self.objective_fails {
            return None;
        }
        if self.probe_overlap {
            let others = OBJECTIVES_RUNNING.fetch_add(1, Ordering::SeqCst);
            std::thread::sleep(Duration::from_micros(200));
            OBJECTIVES_RUNNING.fetch_sub(1, Ordering::SeqCst);
            assert_eq!(others, 0, "two solves ran at the same time");
        }
        Some(x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2])
    }
    fn objective_gradient(&mut self, x: &[f64], _new_x: bool, g: &mut [f64]) -> bool {
        self.maybe_panic(PanicIn::Gradient);
        g[0] = x[0] * x[3] + x[3] * (x[0] + x[1] + x[2]);
        g[1] = x[0] * x[3];
        g[2] = x[0] * x[3] + 1.0;
        g[3] = x[0] * (x[0] + x[1] + x[2]);
        true
    }
    fn constraints(&mut self, x: &[f64], _new_x: bool, g: &mut [f64]) -> bool {
        self.maybe_panic(PanicIn::Constraints);
        g[0] = x[0] * x[1] * x[2] * x[3];
        g[1] = x.iter().map(|v| v * v).sum();
        true
    }
    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        (0..2).flat_map(|r| (0..4).map(move |c| (r, c))).collect()
    }
    fn jacobian_values(&mut self, x: &[f64], _new_x: bool, v: &mut [f64]) -> bool {
        self.maybe_panic(PanicIn::Jacobian);
        v[0] = x[1] * x[2] * x[3];
        v[1] = x[0] * x[2] * x[3];
        v[2] = x[0] * x[1] * x[3];
        v[3] = x[0] * x[1] * x[2];
        for i in 0..4 {
            v[4 + i] = 2.0 * x[i];
        }
        true
    }
    fn hessian_structure(&self) -> Vec<(usize, usize)> {
        self.hessian_structure_calls
            .set(self.hessian_structure_calls.get() + 1);
        (0..4).flat_map(|r| (0..=r).map(move |c| (r, c))).collect()
    }
    fn hessian_values(
        &mut self,
        x: &[f64],
        _new_x: bool,
        o: f64,
        l: &[f64],
        _new_lambda: bool,
        v: &mut [f64],
    ) -> bool {
        self.maybe_panic(PanicIn::Hessian);
        self.hessian_evals += 1;
        v[0] = o * 2.0 * x[3] + l[1] * 2.0; // (0,0)
        v[1] = o * x[3] + l[0] * x[2] * x[3]; // (1,0)
        v[2] = l[1] * 2.0; // (1,1)
        v[3] = o * x[3] + l[0] * x[1] * x[3]; // (2,0)
        v[4] = l[0] * x[0] * x[3]; // (2,1)
        v[5] = l[1] * 2.0; // (2,2)
        v[6] = o * (2.0 * x[0] + x[1] + x[2]) + l[0] * x[1] * x[2]; // (3,0)
        v[7] = o * x[0] + l[0] * x[0] * x[2]; // (3,1)
        v[8] = o * x[0] + l[0] * x[0] * x[1]; // (3,2)
        v[9] = l[1] * 2.0; // (3,3)
        true
    }
}

pub fn assert_close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol,
            "component {i}: {x} vs {y} (tol {tol})"
        );
    }
}
