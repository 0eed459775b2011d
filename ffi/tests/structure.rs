//! Re-solves keep Ipopt's problem structure (`warm_start_same_structure`) only where that is
//! exact: the same bounds as the solve that built it, and an NLP scaling that is the identity.
//! Each case runs two solvers side by side through the same sequence of solves, one with the
//! default options and one that never keeps the structure (an `nlp_scaling_max_gradient` of
//! Ipopt's default value, 100, which the solver does not trust), and asks for the same points
//! and iterations to the bit.

use freepush_ipopt::{OptionValue, Options, Problem, SolveReport, Solver, Start, Status};
use std::time::{Duration, Instant};

/// min k·((x₀ − 1)² + (x₁ − t)² + x₂² + x₀²x₁²/10) s.t. x₀ + x₁ + x₂² + r = b, bounds per
/// case.
#[derive(Clone)]
struct Bowl {
    k: f64,
    t: f64,
    r: f64,
    b: f64,
    lower: [f64; 3],
    upper: [f64; 3],
}

impl Default for Bowl {
    /// The unscaled bowl inside ±10: each case states what it changes.
    fn default() -> Self {
        Bowl {
            k: 1.0,
            t: 2.0,
            r: 0.0,
            b: 2.0,
            lower: [-10.0; 3],
            upper: [10.0; 3],
        }
    }
}

impl Problem for Bowl {
    fn num_variables(&self) -> usize {
        3
    }
    fn num_constraints(&self) -> usize {
        1
    }
    fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower.copy_from_slice(&self.lower);
        upper.copy_from_slice(&self.upper);
    }
    fn constraint_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        (lower[0], upper[0]) = (self.b, self.b);
    }
    fn initial_point(&self, x: &mut [f64]) {
        x.copy_from_slice(&[0.5, 0.5, 0.5]);
    }
    fn objective(&mut self, x: &[f64], _: bool) -> Option<f64> {
        let q = x[0] * x[1];
        let f = (x[0] - 1.0).powi(2) + (x[1] - self.t).powi(2) + x[2] * x[2] + q * q / 10.0;
        Some(self.k * f)
    }
    fn objective_gradient(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        let q = x[0] * x[1];
        g[0] = self.k * (2.0 * (x[0] - 1.0) + q * x[1] / 5.0);
        g[1] = self.k * (2.0 * (x[1] - self.t) + q * x[0] / 5.0);
        g[2] = self.k * 2.0 * x[2];
        true
    }
    fn constraints(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        g[0] = x[0] + x[1] + x[2] * x[2] + self.r;
        true
    }
    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        vec![(0, 0), (0, 1), (0, 2)]
    }
    fn jacobian_values(&mut self, x: &[f64], _: bool, v: &mut [f64]) -> bool {
        v.copy_from_slice(&[1.0, 1.0, 2.0 * x[2]]);
        true
    }
    fn hessian_structure(&self) -> Vec<(usize, usize)> {
        vec![(0, 0), (1, 0), (1, 1), (2, 2)]
    }
    fn hessian_values(
        &mut self,
        x: &[f64],
        _: bool,
        obj_factor: f64,
        lambda: &[f64],
        _: bool,
        v: &mut [f64],
    ) -> bool {
        let s = obj_factor * self.k;
        v[0] = s * (2.0 + x[1] * x[1] / 5.0);
        v[1] = s * (4.0 * x[0] * x[1] / 5.0);
        v[2] = s * (2.0 + x[0] * x[0] / 5.0);
        v[3] = s * 2.0 + 2.0 * lambda[0];
        true
    }
}

fn pair(problem: &Bowl) -> (Solver<Bowl>, Solver<Bowl>) {
    let keeps = Solver::new(problem.clone(), &Options::default()).unwrap();
    let never = Options {
        extra: vec![("nlp_scaling_max_gradient".into(), OptionValue::Num(100.0))],
        ..Options::default()
    };
    (keeps, Solver::new(problem.clone(), &never).unwrap())
}

/// Solves with both, warm from each one's last solution after the first; returns the report of
/// the solver that may keep the structure after checking that it converged and that both
/// ended at the same bits.
fn both(keeps: &mut Solver<Bowl>, never: &mut Solver<Bowl>, first: bool) -> SolveReport {
    let a = both_until(keeps, never, first, None);
    assert_eq!(a.status, Status::Converged, "{a:?}");
    a
}

/// [`both`] with a deadline and whatever status.
fn both_until(
    keeps: &mut Solver<Bowl>,
    never: &mut Solver<Bowl>,
    first: bool,
    deadline: Option<Instant>,
) -> SolveReport {
    let start = || {
        if first {
            Start::Cold
        } else {
            Start::WarmFromLast
        }
    };
    let a = keeps.solve(start(), deadline).unwrap();
    let b = never.solve(start(), deadline).unwrap();
    assert!(!b.structure_reused, "{b:?}");
    assert_eq!((a.status, a.iterations), (b.status, b.iterations));
    let bits = |s: &Solver<Bowl>| -> Vec<u64> {
        let sol = s.solution();
        sol.x
            .iter()
            .chain(&sol.lambda)
            .chain(&sol.z_lower)
            .chain(&sol.z_upper)
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(bits(keeps), bits(never));
    a
}

fn set(keeps: &mut Solver<Bowl>, never: &mut Solver<Bowl>, f: impl Fn(&mut Bowl)) {
    f(keeps.problem_mut());
    f(never.problem_mut());
}

#[test]
fn the_structure_is_kept_while_the_bounds_stay_and_the_results_are_the_same_bits() {
    let problem = Bowl {
        upper: [10.0, 10.0, f64::INFINITY],
        ..Bowl::default()
    };
    let (mut keeps, mut never) = pair(&problem);
    assert!(
        !both(&mut keeps, &mut never, true).structure_reused,
        "first solve"
    );
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    // The problem's data may change: only bounds make a structure.
    set(&mut keeps, &mut never, |p| p.t = 1.5);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    // A constraint's bounds are bounds.
    set(&mut keeps, &mut never, |p| p.b = 2.5);
    assert!(!both(&mut keeps, &mut never, false).structure_reused);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    // A bound's value: rebuilt, then kept again.
    set(&mut keeps, &mut never, |p| p.lower[0] = 1.2);
    assert!(!both(&mut keeps, &mut never, false).structure_reused);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    // A fixed variable leaves the problem; then it comes back.
    set(&mut keeps, &mut never, |p| {
        (p.lower[2], p.upper[2]) = (0.25, 0.25)
    });
    assert!(!both(&mut keeps, &mut never, false).structure_reused);
    assert_eq!(keeps.solution().x[2], 0.25);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    set(&mut keeps, &mut never, |p| {
        (p.lower[2], p.upper[2]) = (-10.0, 10.0)
    });
    assert!(!both(&mut keeps, &mut never, false).structure_reused);
    // A bound that goes to infinity.
    set(&mut keeps, &mut never, |p| p.upper[2] = f64::INFINITY);
    assert!(!both(&mut keeps, &mut never, false).structure_reused);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
}

#[test]
fn a_scaling_that_is_not_the_identity_at_the_start_is_recomputed_every_solve() {
    // k = 1000: the objective gradient exceeds 100 at the start and at every optimum below,
    // so Ipopt scales the objective.
    let problem = Bowl {
        k: 1000.0,
        ..Bowl::default()
    };
    let (mut keeps, mut never) = pair(&problem);
    both(&mut keeps, &mut never, true);
    for t in [2.0, 1.5, 1.0] {
        set(&mut keeps, &mut never, |p| p.t = t);
        assert!(!both(&mut keeps, &mut never, false).structure_reused);
    }
    // A cold start puts the gradient beyond the cut-off again.
    assert!(!both(&mut keeps, &mut never, true).structure_reused);
}

#[test]
fn a_solve_that_took_no_step_leaves_nothing_to_keep() {
    let problem = Bowl::default();
    let (mut keeps, mut never) = pair(&problem);
    // A deadline already past stops each solve at its starting point: no KKT matrix was
    // factored, so the linear solver has no structure to keep (Ipopt would throw
    // INVALID_WARMSTART, as the closed loop's first warm step after a converged template
    // showed).
    let past = Some(Instant::now() - Duration::from_secs(1));
    for first in [true, false] {
        let r = both_until(&mut keeps, &mut never, first, past);
        assert_eq!(
            (r.status, r.iterations),
            (Status::DeadlineReached, 0),
            "{r:?}"
        );
        assert!(!r.structure_reused);
    }
    assert!(!both(&mut keeps, &mut never, false).structure_reused);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    // A solve that keeps the structure and takes no step leaves it factored.
    let r = both_until(&mut keeps, &mut never, false, past);
    assert!(r.structure_reused && r.iterations == 0, "{r:?}");
    assert!(both(&mut keeps, &mut never, false).structure_reused);
}

#[test]
fn the_restoration_phase_works_on_a_kept_structure() {
    // x₀, x₁ >= −1: x₀ + x₁ + x₂² >= −2, so b − r < −2 is infeasible and Ipopt's line search
    // fails into its restoration phase, which shares the linear solver.
    let problem = Bowl {
        lower: [-1.0, -1.0, -10.0],
        ..Bowl::default()
    };
    let (mut keeps, mut never) = pair(&problem);
    both(&mut keeps, &mut never, true);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
    set(&mut keeps, &mut never, |p| p.r = 10.0);
    let r = both_until(&mut keeps, &mut never, false, None);
    assert!(r.structure_reused, "{r:?}");
    assert_eq!(r.status, Status::Infeasible, "{r:?}");
    // And back to a feasible problem, from the infeasible solve's point and from cold.
    set(&mut keeps, &mut never, |p| p.r = 0.0);
    both(&mut keeps, &mut never, false);
    both(&mut keeps, &mut never, true);
    assert!(both(&mut keeps, &mut never, false).structure_reused);
}
