//! `mpc.linear_solver = structured` against MUMPS on the OCP itself: the same plans in every
//! configuration the service accepts (horizons, substeps, push-force rows, delays, paths,
//! stable mode, the limited-memory Hessian), and the KKT matrices Ipopt hands our solver in
//! cold and warm steps checked against a dense eigendecomposition.

use freepush_ipopt::kkt::{self, Outcome, SymmetricTriplets};
use freepush_server::config::{BoxPath, LinearSolver, MpcMode, PathFinish};
use freepush_server::controller::{route::route, ControllerTuning};
use freepush_server::{Config, Controller, HessianStrategy};
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use std::sync::{Arc, Mutex, MutexGuard};

/// The recorder of [`kkt::record`] is process-wide: while one test records,
/// the solves of the others running beside it would be recorded too. Each
/// test holds this for its whole run.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

const START: [f64; 9] = [0.0; 9];
const GOAL: [f64; 3] = [1.2, 0.4, 0.0];

/// Solves to convergence at a tight tolerance, so that both solvers' answers are the
/// problem's, not where each stopped.
fn converged(mut c: Config) -> Config {
    c.mpc.tol = 1e-10;
    c.mpc.max_iter = 1000;
    c.mpc.deadline_ms = 10_000.0;
    c.mpc.cold_iterations = 0;
    c.mpc.warm_iterations = 0;
    c
}

fn controller(c: &Config, solver: LinearSolver, route: Option<&Arc<BoxPath>>) -> Controller {
    let mut c = c.clone();
    c.mpc.linear_solver = solver;
    let mut ctl = Controller::new(c).unwrap();
    ctl.set_path(route.cloned());
    ctl
}

/// Four steps, the measured state always the MUMPS plan's prediction: the commands agree to
/// 1e-8 and the plans' states to 1e-6 (with the limited-memory Hessian, whose iterates
/// amplify rounding, to `loose` and 100 · `loose`, and either success status).
fn same_plans(name: &str, c: Config, route: Option<Arc<BoxPath>>) {
    same_plans_within(name, c, route, 1e-8)
}

fn same_plans_within(name: &str, c: Config, route: Option<Arc<BoxPath>>, loose: f64) {
    let c = converged(c);
    let mut mumps = controller(&c, LinearSolver::Mumps, route.as_ref());
    let mut ours = controller(&c, LinearSolver::Structured, route.as_ref());
    let mut state = START;
    let mut tracker = freepush_server::config::PathTracker::new();
    let model = c.model();
    for step in 0..4 {
        let (a, b) = if let Some(route) = &route {
            let status = tracker.observe(route, Controller::path_box(&model, &state));
            (
                mumps.step_path(&state, status).unwrap(),
                ours.step_path(&state, status).unwrap(),
            )
        } else {
            (
                mumps.step(&state, GOAL).unwrap(),
                ours.step(&state, GOAL).unwrap(),
            )
        };
        assert!(
            a.status.is_success(),
            "{name} step {step}: mumps {:?}",
            a.status
        );
        if loose == 1e-8 {
            assert_eq!(a.status, b.status, "{name} step {step}");
        } else {
            assert!(
                b.status.is_success(),
                "{name} step {step}: ours {:?}",
                b.status
            );
        }
        let dv = (a.command.v - b.command.v).abs();
        let dw = (a.command.omega - b.command.omega).abs();
        assert!(
            dv <= loose && dw <= loose,
            "{name} step {step}: command differs by {dv:e}, {dw:e}"
        );
        for (k, (x, y)) in a.plan.states.iter().zip(&b.plan.states).enumerate() {
            for i in 0..x.len() {
                assert!(
                    (x[i] - y[i]).abs() <= 100.0 * loose,
                    "{name} step {step}: state {k}[{i}] {} vs {}",
                    x[i],
                    y[i]
                );
            }
        }
        state = a.plan.states[1];
    }
}

#[test]
fn the_default_problem_gets_the_same_plans() {
    let _one = one_at_a_time();
    same_plans("default", Config::default(), None);
}

#[test]
fn short_horizons_substeps_and_push_force_rows_get_the_same_plans() {
    let _one = one_at_a_time();
    let mut c = Config::default();
    c.mpc.horizon = 10;
    c.mpc.substeps = 3;
    same_plans("horizon 10, substeps 3", c, None);
    let mut c = Config::default();
    c.mpc.horizon = 2;
    same_plans("horizon 2", c, None);
    let mut c = Config::default();
    c.mpc.min_push_force = Some(0.2);
    c.mpc.delay_periods = 2;
    same_plans("push force, delay", c, None);
}

#[test]
fn stable_mode_paths_and_limited_memory_get_the_same_plans() {
    let _one = one_at_a_time();
    let mut c = Config::default();
    c.mpc.mode = MpcMode::Stable;
    same_plans("stable", c, None);
    let mut c = Config::default();
    c.mpc.hessian = HessianStrategy::LimitedMemory;
    same_plans_within("limited memory", c, None, 1e-5);
    let lead_in = ControllerTuning::default().route.lead_in_margin;
    let points = route([0.0; 3], [1.2, 0.6], 0.6, lead_in).unwrap();
    let route = Arc::new(BoxPath::new(points, None, 0.2, PathFinish::Stop).unwrap());
    same_plans("path", Config::default(), Some(route));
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

/// A factor of `m`'s dense form `d` against the eigendecomposition: the count of negative
/// eigenvalues, and a solve's residual at Ipopt's accuracy. Returns false for a singular
/// verdict (which the reference must confirm).
fn check(what: &str, m: &SymmetricTriplets, d: &DMatrix<f64>, threshold: f64) -> bool {
    let eig = SymmetricEigen::new(d.clone()).eigenvalues;
    let max = eig.amax();
    let min = eig.iter().fold(f64::INFINITY, |m, x| m.min(x.abs()));
    let negatives = eig.iter().filter(|&&x| x < 0.0).count();
    let settings = kkt::PivotSettings::with_threshold(threshold);
    let Some(f) = kkt::factorize(m, &settings).unwrap() else {
        assert!(
            min <= 1e-9 * max,
            "{what}: singular, but min |λ| {min:e} of {max:e}"
        );
        return false;
    };
    if min > 1e-10 * max {
        assert_eq!(f.negative_eigenvalues, negatives, "{what}: inertia");
    }
    let b: Vec<f64> = (0..m.n).map(|i| ((i * 31) % 7) as f64 - 3.0).collect();
    let mut x = b.clone();
    f.solve(&mut x);
    let (xv, bv) = (DVector::from_vec(x), DVector::from_vec(b));
    let res = (d * &xv - &bv).amax();
    let scale = d.abs().row_sum().max() * xv.amax() + bv.amax();
    if min > 1e-8 * max {
        assert!(res <= 1e-9 * scale, "{what}: residual {res:e} of {scale:e}");
    }
    true
}

/// The matrices of a cold step and three warm ones, as Ipopt handed them over (with whatever
/// δw and δc it chose), then each shifted: by +δ on the diagonal (what a larger δw does), and
/// by its eigenvalue nearest zero (nearly singular). One test records at a time (recording
/// is process-wide), so this is the only recording test in this binary.
#[test]
fn kkt_matrices_of_real_steps_have_the_reference_inertia() {
    let _one = one_at_a_time();
    let mut c = converged(Config::default());
    c.mpc.horizon = 8;
    c.mpc.min_push_force = Some(0.1);
    c.mpc.linear_solver = LinearSolver::Structured;
    let mut ctl = Controller::new(c).unwrap();
    kkt::record(400);
    let mut state = START;
    for _ in 0..4 {
        let out = ctl.step(&state, GOAL).unwrap();
        assert!(out.status.is_success());
        state = out.plan.states[1];
    }
    let recorded = kkt::take_recorded();
    assert!(recorded.len() >= 8, "{} matrices", recorded.len());
    let mut factored = 0;
    for (k, r) in recorded.iter().enumerate() {
        let d = dense(&r.matrix);
        match r.outcome {
            Outcome::Factored {
                negative_eigenvalues,
            } => {
                factored += 1;
                let eig = SymmetricEigen::new(d.clone()).eigenvalues;
                let min = eig.iter().fold(f64::INFINITY, |m, x| m.min(x.abs()));
                if min > 1e-10 * eig.amax() {
                    let negatives = eig.iter().filter(|&&x| x < 0.0).count();
                    assert_eq!(negative_eigenvalues, negatives, "matrix {k}");
                }
            }
            Outcome::Singular { .. } => {}
        }
        check(&format!("matrix {k}"), &r.matrix, &d, r.settings.threshold);
        if k % 5 != 0 {
            continue;
        }
        // Shifted copies (a diagonal entry appended per row: duplicates are summed).
        let eig = SymmetricEigen::new(d.clone()).eigenvalues;
        let nearest = eig
            .iter()
            .copied()
            .min_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap();
        for (shift, what) in [(1e-4, "+1e-4"), (1.0, "+1"), (-nearest, "nearly singular")] {
            let mut m = r.matrix.clone();
            for i in 0..m.n {
                m.rows.push(i);
                m.cols.push(i);
                m.values.push(shift);
            }
            let mut ds = d.clone();
            for i in 0..m.n {
                ds[(i, i)] += shift;
            }
            for threshold in [1e-8, 1e-4] {
                check(&format!("matrix {k} {what}"), &m, &ds, threshold);
            }
        }
    }
    assert!(factored >= 8);
}
