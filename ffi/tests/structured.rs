//! The `structured` linear solver inside real Ipopt solves: the same optimum as MUMPS, and
//! the KKT matrices Ipopt handed it (recorded) checked against a dense eigendecomposition.

mod common;

use common::{Hs71, F_STAR, X_STAR};
use freepush_ipopt::kkt::{self, Outcome, SymmetricTriplets};
use freepush_ipopt::{LinearSolver, Options, Problem, Solver, Start, Status};
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use std::sync::Mutex;

/// Recording is process-wide: tests that record take turns.
static RECORDING: Mutex<()> = Mutex::new(());

fn options(linear_solver: LinearSolver) -> Options {
    Options {
        linear_solver,
        ..Options::default()
    }
}

fn dense(m: &SymmetricTriplets) -> DMatrix<f64> {
    let mut d = DMatrix::zeros(m.n, m.n);
    for k in 0..m.values.len() {
        let (i, j) = (m.rows[k], m.cols[k]);
        d[(i, j)] += m.values[k];
        if i != j {
            d[(j, i)] += m.values[k];
        }
    }
    d
}

/// Every recorded matrix: a singular verdict only for a (numerically) singular matrix; a
/// factor with the reference's count of negative eigenvalues and a solve at Ipopt's accuracy.
/// Returns how many were singular.
fn check_recorded(recorded: &[kkt::Recorded]) -> usize {
    assert!(!recorded.is_empty());
    let mut singular = 0;
    for (k, r) in recorded.iter().enumerate() {
        let d = dense(&r.matrix);
        let eig = SymmetricEigen::new(d.clone()).eigenvalues;
        let max = eig.amax();
        let min = eig.iter().fold(f64::INFINITY, |m, x| m.min(x.abs()));
        let negatives = eig.iter().filter(|&&x| x < 0.0).count();
        match r.outcome {
            Outcome::Singular { .. } => {
                singular += 1;
                assert!(
                    min <= 1e-9 * max,
                    "matrix {k}: singular but min |λ| {min:e} of {max:e}"
                );
            }
            Outcome::Factored {
                negative_eigenvalues,
            } => {
                if min > 1e-10 * max {
                    assert_eq!(negative_eigenvalues, negatives, "matrix {k}: inertia");
                }
                let f = kkt::factorize(&r.matrix, &r.settings).unwrap().unwrap();
                assert_eq!(f.negative_eigenvalues, negative_eigenvalues);
                let b: Vec<f64> = (0..r.matrix.n).map(|i| (i % 5) as f64 - 2.0).collect();
                let mut x = b.clone();
                f.solve(&mut x);
                let (xv, bv) = (DVector::from_vec(x), DVector::from_vec(b));
                let res = (&d * &xv - &bv).amax();
                let scale = d.abs().row_sum().max() * xv.amax() + bv.amax();
                if min > 1e-8 * max {
                    assert!(
                        res <= 1e-10 * scale,
                        "matrix {k}: residual {res:e} of {scale:e}"
                    );
                }
            }
        }
    }
    singular
}

#[test]
fn hs71_ends_where_mumps_ends_and_its_kkt_matrices_check_out() {
    let _turn = RECORDING.lock().unwrap_or_else(|e| e.into_inner());
    let mut mumps = Solver::new(Hs71::default(), &options(LinearSolver::Mumps)).unwrap();
    let reference = mumps.solve(Start::Cold, None).unwrap();
    assert_eq!(reference.status, Status::Converged);

    kkt::record(1000);
    let mut ours = Solver::new(Hs71::default(), &options(LinearSolver::Structured)).unwrap();
    let report = ours.solve(Start::Cold, None).unwrap();
    let warm = ours.solve(Start::WarmFromLast, None).unwrap();
    let recorded = kkt::take_recorded();
    assert_eq!(report.status, Status::Converged);
    assert_eq!(warm.status, Status::Converged);
    assert!((report.objective - reference.objective).abs() <= 1e-8);
    assert!((report.objective - F_STAR).abs() <= 1e-6);
    for i in 0..4 {
        assert!((ours.solution().x[i] - mumps.solution().x[i]).abs() <= 1e-8);
        assert!((ours.solution().x[i] - X_STAR[i]).abs() <= 1e-6);
    }
    // HS71: 4 variables, the slack of its inequality, its equality and inequality rows.
    assert!(recorded.iter().all(|r| r.matrix.n == 7));
    check_recorded(&recorded);

    // MUMPS still works in the same process after MA27 has been registered.
    let again = Solver::new(Hs71::default(), &options(LinearSolver::Mumps))
        .unwrap()
        .solve(Start::Cold, None)
        .unwrap();
    assert_eq!(again.iterations, reference.iterations);
}

/// min x² + y²  s.t.  x + y = 1  and  2x + 2y = 2: the constraint Jacobian has rank 1, so
/// Ipopt's KKT matrix is singular until it adds −δc.
struct Dependent;

impl Problem for Dependent {
    fn num_variables(&self) -> usize {
        2
    }
    fn num_constraints(&self) -> usize {
        2
    }
    fn variable_bounds(&self, l: &mut [f64], u: &mut [f64]) {
        l.fill(f64::NEG_INFINITY);
        u.fill(f64::INFINITY);
    }
    fn constraint_bounds(&self, l: &mut [f64], u: &mut [f64]) {
        l.copy_from_slice(&[1.0, 2.0]);
        u.copy_from_slice(&[1.0, 2.0]);
    }
    fn initial_point(&self, x: &mut [f64]) {
        x.copy_from_slice(&[3.0, -1.0]);
    }
    fn objective(&mut self, x: &[f64], _: bool) -> Option<f64> {
        Some(x[0] * x[0] + x[1] * x[1])
    }
    fn objective_gradient(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        g.copy_from_slice(&[2.0 * x[0], 2.0 * x[1]]);
        true
    }
    fn constraints(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        g.copy_from_slice(&[x[0] + x[1], 2.0 * x[0] + 2.0 * x[1]]);
        true
    }
    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        vec![(0, 0), (0, 1), (1, 0), (1, 1)]
    }
    fn jacobian_values(&mut self, _: &[f64], _: bool, v: &mut [f64]) -> bool {
        v.copy_from_slice(&[1.0, 1.0, 2.0, 2.0]);
        true
    }
    fn hessian_structure(&self) -> Vec<(usize, usize)> {
        vec![(0, 0), (1, 1)]
    }
    fn hessian_values(
        &mut self,
        _: &[f64],
        _: bool,
        obj_factor: f64,
        _: &[f64],
        _: bool,
        v: &mut [f64],
    ) -> bool {
        v.fill(2.0 * obj_factor);
        true
    }
}

#[test]
fn dependent_constraints_are_reported_singular_and_the_solve_recovers() {
    let _turn = RECORDING.lock().unwrap_or_else(|e| e.into_inner());
    let mut mumps = Solver::new(Dependent, &options(LinearSolver::Mumps)).unwrap();
    let reference = mumps.solve(Start::Cold, None).unwrap();
    kkt::record(1000);
    let mut ours = Solver::new(Dependent, &options(LinearSolver::Structured)).unwrap();
    let report = ours.solve(Start::Cold, None).unwrap();
    let recorded = kkt::take_recorded();
    assert!(report.status.is_success(), "{:?}", report.status);
    assert!(reference.status.is_success(), "{:?}", reference.status);
    for i in 0..2 {
        assert!((ours.solution().x[i] - 0.5).abs() <= 1e-7);
    }
    assert!(
        check_recorded(&recorded) >= 1,
        "the first matrix is singular"
    );
}
