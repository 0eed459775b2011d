mod common;

use common::{assert_close, Hs71, PanicIn, F_STAR, X_STAR};
use freepush_ipopt::{
    Error, HessianMode, IterationBudget, OptionValue, Options, SolveReport, Solver, Start, Status,
};
use std::time::{Duration, Instant};

fn solve(solver: &mut Solver<Hs71>, start: Start<'_>) -> SolveReport {
    solver.solve(start, None).expect("solve")
}

fn check_hs71_optimum(solver: &Solver<Hs71>, report: &SolveReport) {
    assert_eq!(report.status, Status::Converged, "{report:?}");
    assert_eq!(report.ipopt_status, 0);
    assert!(report.solution_updated);
    assert_close(&solver.solution().x, &X_STAR, 1e-6);
    assert!((report.objective - F_STAR).abs() < 1e-6, "{report:?}");
    assert!(report.constraint_violation < 1e-8, "{report:?}");
    assert!(report.iterations > 0);
}

#[test]
fn hs71_exact_hessian() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    assert_eq!(solver.problem().hessian_structure_calls.get(), 1);
    let report = solve(&mut solver, Start::Cold);
    println!("hs71 exact: {report:?}");
    check_hs71_optimum(&solver, &report);
    assert!(solver.problem().hessian_evals > 0);
    // Known multipliers of HS71 (Ipopt's sign convention).
    assert_close(
        &solver.solution().lambda,
        &[-0.552_293_6, 0.161_468_5],
        1e-6,
    );
    assert!((solver.solution().z_lower[0] - 1.087_872).abs() < 1e-5);
    // The structure is not re-queried from the problem by later solves.
    solve(&mut solver, Start::Cold);
    assert_eq!(solver.problem().hessian_structure_calls.get(), 1);
}

#[test]
fn hs71_limited_memory() {
    let opts = Options {
        hessian: HessianMode::LimitedMemory,
        ..Default::default()
    };
    let mut solver = Solver::new(Hs71::default(), &opts).unwrap();
    let report = solve(&mut solver, Start::Cold);
    println!("hs71 limited-memory: {report:?}");
    check_hs71_optimum(&solver, &report);
    assert_eq!(solver.problem().hessian_structure_calls.get(), 0);
    assert_eq!(solver.problem().hessian_evals, 0);
}

#[test]
fn hs71_primal_start() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    let report = solve(&mut solver, Start::Primal(&[1.0, 4.5, 4.0, 1.5]));
    check_hs71_optimum(&solver, &report);
}

/// Iterations of a cold solve of the given problem on a fresh solver.
fn fresh_cold_iterations(problem: Hs71) -> (u32, Vec<f64>) {
    let mut s = Solver::new(problem, &Options::default()).unwrap();
    let r = solve(&mut s, Start::Cold);
    assert_eq!(r.status, Status::Converged);
    (r.iterations, s.solution().x.clone())
}

#[test]
fn warm_start_cuts_iterations_and_cold_still_works() {
    let perturbed = || Hs71 {
        sum_sq: 40.5,
        prod_lb: 25.5,
        ..Default::default()
    };
    let (fresh_cold, x_ref) = fresh_cold_iterations(perturbed());
    let (fresh_cold_nominal, _) = fresh_cold_iterations(Hs71::default());

    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    let first = solve(&mut solver, Start::Cold);
    assert_eq!(first.status, Status::Converged);
    assert_eq!(first.iterations, fresh_cold_nominal);

    solver.problem_mut().sum_sq = 40.5;
    solver.problem_mut().prod_lb = 25.5;
    let previous = solver.solution().clone();

    let warm = solve(&mut solver, Start::Warm(&previous));
    assert_eq!(warm.status, Status::Converged, "{warm:?}");
    assert_close(&solver.solution().x, &x_ref, 1e-6);

    // Back to cold on the same instance: must behave exactly like a fresh solver, which shows
    // that warm_start_init_point/mu_init changes between ReOptimizeTNLP calls take effect.
    let cold = solve(&mut solver, Start::Cold);
    assert_eq!(cold.status, Status::Converged);
    assert_close(&solver.solution().x, &x_ref, 1e-6);
    assert_eq!(cold.iterations, fresh_cold);

    // And warm again, from the (identical) last solution.
    let warm_again = solve(&mut solver, Start::Warm(&previous));
    assert_eq!(warm_again.iterations, warm.iterations);
    let warm_last = solve(&mut solver, Start::WarmFromLast);
    assert_eq!(warm_last.status, Status::Converged);

    println!(
        "iterations: nominal cold {} | perturbed: fresh cold {fresh_cold}, warm {} ({:?}), \
         cold on same instance {} ({:?}), warm again {}, warm from its own solution {}",
        first.iterations,
        warm.iterations,
        warm.solve_time,
        cold.iterations,
        cold.solve_time,
        warm_again.iterations,
        warm_last.iterations
    );
    assert!(
        warm.iterations < cold.iterations,
        "warm {} vs cold {}",
        warm.iterations,
        cold.iterations
    );
    assert!(warm_last.iterations <= warm.iterations);
}

/// Stops at the initial point and returns Ipopt's dual infeasibility there, which shows what
/// multipliers Ipopt started from.
fn inf_du_at_start(solver: &mut Solver<Hs71>, start: Start<'_>) -> f64 {
    let r = solver.solve(start, Some(Instant::now())).unwrap();
    assert_eq!((r.status, r.iterations), (Status::DeadlineReached, 0));
    r.dual_infeasibility
}

#[test]
fn start_modes_take_effect_at_iteration_zero() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    // Cold: Ipopt's least-squares multipliers give inf_du 0.53 at (1, 5, 5, 1); zero
    // multipliers (what a cold start in warm-start mode would use) would give max|grad f| = 12.
    let cold0 = inf_du_at_start(&mut solver, Start::Cold);
    assert!(cold0 < 1.0, "{cold0}");
    solve(&mut solver, Start::Cold);
    let optimum = solver.solution().clone();
    // Warm from the optimum: the multipliers are used, so the point is dual feasible.
    let warm0 = inf_du_at_start(&mut solver, Start::Warm(&optimum));
    assert!(warm0 < 1e-4, "{warm0}");
    // The same x without multipliers is not.
    let primal0 = inf_du_at_start(&mut solver, Start::Primal(&optimum.x));
    assert!(primal0 > 1e-2, "{primal0}");
    // Cold again after warm: exactly as at first.
    assert_eq!(inf_du_at_start(&mut solver, Start::Cold), cold0);
    let warm = solve(&mut solver, Start::Warm(&optimum)).iterations;
    let primal = solve(&mut solver, Start::Primal(&optimum.x)).iterations;
    println!("from the optimum: inf_du(0) cold {cold0:.3e} warm {warm0:.3e} primal {primal0:.3e}; iterations warm {warm} primal {primal}");
    assert!(warm < primal, "warm {warm} primal {primal}");
}

#[test]
fn primal_start_after_warm_uses_cold_multipliers() {
    let x0 = [1.0, 4.5, 4.0, 1.5];
    let mut fresh = Solver::new(Hs71::default(), &Options::default()).unwrap();
    let expected = solve(&mut fresh, Start::Primal(&x0)).iterations;

    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    solve(&mut solver, Start::Cold);
    solve(&mut solver, Start::WarmFromLast);
    let r = solve(&mut solver, Start::Primal(&x0));
    assert_eq!(r.iterations, expected);
}

#[test]
fn bounds_may_change_between_solves() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    solve(&mut solver, Start::Cold);
    // Raise x1's lower bound past its optimum: it stays active at the new value.
    solver.problem_mut().x_lower[0] = 1.1;
    let r = solve(&mut solver, Start::WarmFromLast);
    assert_eq!(r.status, Status::Converged);
    assert!((solver.solution().x[0] - 1.1).abs() < 1e-7);
    // Fix x4 (x_l == x_u makes Ipopt drop it from the problem): the structure changes.
    solver.problem_mut().x_lower[3] = 1.5;
    solver.problem_mut().x_upper[3] = 1.5;
    let r = solve(&mut solver, Start::WarmFromLast);
    assert_eq!(r.status, Status::Converged, "{r:?}");
    assert_eq!(solver.solution().x[3], 1.5);
    // And unfix it again.
    solver.problem_mut().x_lower = [1.0; 4];
    solver.problem_mut().x_upper = [5.0; 4];
    let r = solve(&mut solver, Start::WarmFromLast);
    check_hs71_optimum(&solver, &r);
}

#[test]
fn failures_before_the_first_iterate_do_not_crash() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    solve(&mut solver, Start::Cold);
    // Change the bound structure (fix x4) and fail at the starting point: Ipopt has no new
    // iterate, which must not make it finalize with the old one in the new spaces.
    solver.problem_mut().x_lower[3] = 1.5;
    solver.problem_mut().x_upper[3] = 1.5;
    solver.problem_mut().objective_fails = true;
    let r = solve(&mut solver, Start::Cold);
    println!("objective fails at start: {r:?}");
    assert_eq!((r.status, r.ipopt_status), (Status::Failed, -13));
    assert!(!r.solution_updated && r.objective.is_nan());
    // The solution still is the first solve's.
    assert_close(&solver.solution().x, &X_STAR, 1e-6);
    let r = solve(&mut solver, Start::WarmFromLast);
    assert_eq!(r.status, Status::Failed);
    // Inconsistent bounds are caught before Ipopt sees them.
    solver.problem_mut().objective_fails = false;
    solver.problem_mut().x_lower[3] = 1.6;
    assert!(matches!(
        solver.solve(Start::Cold, None),
        Err(Error::InvalidBounds(_))
    ));
    solver.problem_mut().x_upper[3] = f64::NAN;
    assert!(matches!(
        solver.solve(Start::Cold, None),
        Err(Error::InvalidBounds(_))
    ));
    solver.problem_mut().x_lower = [1.0; 4];
    solver.problem_mut().x_upper = [5.0; 4];
    let r = solve(&mut solver, Start::Cold);
    check_hs71_optimum(&solver, &r);
}

#[test]
fn deadline_stops_a_slow_solve() {
    let problem = Hs71 {
        eval_sleep: Duration::from_millis(5),
        ..Default::default()
    };
    let opts = Options {
        max_iter: 1_000_000,
        tol: 1e-14,
        acceptable_iter: 0,
        ..Default::default()
    };
    let mut solver = Solver::new(problem, &opts).unwrap();
    let t0 = Instant::now();
    let r = solver
        .solve(Start::Cold, Some(t0 + Duration::from_millis(30)))
        .unwrap();
    let took = t0.elapsed();
    println!("deadline 30 ms: {r:?}, wall {took:?}");
    assert_eq!(r.status, Status::DeadlineReached);
    assert_eq!(r.ipopt_status, 5);
    assert!(r.iterations >= 1 && r.iterations < 8, "{r:?}");
    // One iteration evaluates f a few times at 5 ms each.
    assert!(took < Duration::from_millis(200), "{took:?}");
    assert!(r.solution_updated);

    // A deadline in the past stops at the initial point.
    let r = solver.solve(Start::Cold, Some(Instant::now())).unwrap();
    assert_eq!((r.status, r.iterations), (Status::DeadlineReached, 0));

    // Without a deadline the same solver converges: the stop was not sticky.
    solver.problem_mut().eval_sleep = Duration::ZERO;
    let r = solver.solve(Start::Cold, None).unwrap();
    assert_eq!(r.status, Status::Converged);
    let r = solver
        .solve(Start::Cold, Some(Instant::now() + Duration::from_secs(60)))
        .unwrap();
    assert_eq!(r.status, Status::Converged);
}

#[test]
fn iteration_limit_is_a_status() {
    let opts = Options {
        max_iter: 2,
        ..Default::default()
    };
    let mut solver = Solver::new(Hs71::default(), &opts).unwrap();
    let r = solve(&mut solver, Start::Cold);
    assert_eq!(
        (r.status, r.ipopt_status, r.iterations),
        (Status::IterationLimit, -1, 2)
    );
    assert!(r.solution_updated && r.objective.is_finite());
}

#[test]
fn a_budget_stops_a_solve_after_its_iterations_at_a_point_within_its_violation() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    let full = solve(&mut solver, Start::Cold);
    assert_eq!(full.status, Status::Converged);
    assert!(full.iterations > 3, "{full:?}");

    // Any violation accepted: it stops at exactly the budget's iterations.
    let any = IterationBudget {
        iterations: 2,
        max_violation: 1e300,
    };
    let r = solver
        .solve_with_budget(Start::Cold, None, Some(any))
        .unwrap();
    assert_eq!((r.status, r.iterations), (Status::Truncated, 2), "{r:?}");
    assert!(r.status.is_usable() && !r.status.is_success());
    assert!(r.solution_updated && r.objective.is_finite());

    // No violation accepted: the budget never stops it, and it converges as without one.
    let none = IterationBudget {
        iterations: 1,
        max_violation: 0.0,
    };
    let r = solver
        .solve_with_budget(Start::Cold, None, Some(none))
        .unwrap();
    assert_eq!(
        (r.status, r.iterations),
        (Status::Converged, full.iterations)
    );

    // In between: it goes on past the budget's iterations until the violation is within it.
    let v = 1e-3;
    let some = IterationBudget {
        iterations: 1,
        max_violation: v,
    };
    let r = solver
        .solve_with_budget(Start::Cold, None, Some(some))
        .unwrap();
    assert_eq!(r.status, Status::Truncated, "{r:?}");
    assert!(r.constraint_violation <= v, "{r:?}");
    assert!(r.iterations > 2 && r.iterations < full.iterations, "{r:?}");

    // A plain solve afterwards is not truncated.
    assert_eq!(solve(&mut solver, Start::Cold).status, Status::Converged);
}

#[test]
fn a_budget_of_no_iterations_or_a_bad_violation_is_an_error() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    for budget in [
        IterationBudget {
            iterations: 0,
            max_violation: 1.0,
        },
        IterationBudget {
            iterations: 1,
            max_violation: f64::NAN,
        },
        IterationBudget {
            iterations: 1,
            max_violation: -1.0,
        },
    ] {
        let e = solver
            .solve_with_budget(Start::Cold, None, Some(budget))
            .unwrap_err();
        assert!(matches!(e, Error::InvalidBudget(_)), "{e}");
    }
}

#[test]
fn infeasible_is_a_status() {
    // x1 x2 x3 x4 >= 700 is impossible with sum x_i^2 = 40.
    let problem = Hs71 {
        prod_lb: 700.0,
        ..Default::default()
    };
    let mut solver = Solver::new(problem, &Options::default()).unwrap();
    let r = solve(&mut solver, Start::Cold);
    println!("infeasible: {r:?}");
    assert_eq!(r.status, Status::Infeasible, "{r:?}");
}

#[test]
fn panicking_callback_is_an_error_and_solver_survives() {
    for place in [
        PanicIn::Bounds,
        PanicIn::InitialPoint,
        PanicIn::Objective,
        PanicIn::Gradient,
        PanicIn::Constraints,
        PanicIn::Jacobian,
        PanicIn::Hessian,
    ] {
        let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
        // Warm up once so that the panicking solve is a ReOptimizeTNLP.
        solve(&mut solver, Start::Cold);
        solver.problem_mut().panic_in = Some(place);
        match solver.solve(Start::Cold, None) {
            Err(Error::CallbackPanicked(msg)) => {
                assert_eq!(msg, format!("test panic in {place:?}"))
            }
            other => panic!("{place:?}: expected CallbackPanicked, got {other:?}"),
        }
        solver.problem_mut().panic_in = None;
        let r = solve(&mut solver, Start::Cold);
        check_hs71_optimum(&solver, &r);
        let r = solve(&mut solver, Start::WarmFromLast);
        assert_eq!(r.status, Status::Converged, "{place:?} then warm: {r:?}");
    }
}

#[test]
fn panic_in_the_first_solve() {
    let problem = Hs71 {
        panic_in: Some(PanicIn::Jacobian),
        ..Default::default()
    };
    let mut solver = Solver::new(problem, &Options::default()).unwrap();
    assert!(matches!(
        solver.solve(Start::Cold, None),
        Err(Error::CallbackPanicked(_))
    ));
    solver.problem_mut().panic_in = None;
    let r = solve(&mut solver, Start::Cold);
    check_hs71_optimum(&solver, &r);
}

fn new_with_extra(name: &str, value: OptionValue) -> Result<Solver<Hs71>, Error> {
    let opts = Options {
        extra: vec![(name.to_owned(), value)],
        ..Default::default()
    };
    Solver::new(Hs71::default(), &opts)
}

#[test]
fn bad_options_are_reported_by_name() {
    let cases = [
        ("no_such_option", OptionValue::Num(1.0)),
        ("tol", OptionValue::Num(-1.0)),
        ("mu_strategy", OptionValue::Str("sometimes".into())),
        ("max_iter", OptionValue::Num(5.0)),
        ("max_iter", OptionValue::Int(-3)),
        ("print_level", OptionValue::Int(99)),
    ];
    for (name, value) in cases {
        match new_with_extra(name, value.clone()) {
            Err(Error::InvalidOption { name: n, value: v }) => {
                assert_eq!(n, name);
                assert_eq!(v, value.to_string());
            }
            Err(e) => panic!("{name}: expected InvalidOption, got {e:?}"),
            Ok(_) => panic!("{name} = {value}: accepted"),
        }
    }
    // Typed values are checked before Ipopt sees them.
    let opts = Options {
        tol: -1.0,
        ..Default::default()
    };
    assert!(matches!(
        Solver::new(Hs71::default(), &opts),
        Err(Error::InvalidOption { name, .. }) if name == "tol"
    ));
    assert!(matches!(
        new_with_extra("warm_start_init_point", OptionValue::Str("yes".into())),
        Err(Error::ReservedOption { .. })
    ));
    // A good extra option is accepted and used.
    let mut s = new_with_extra("max_iter", OptionValue::Int(1)).unwrap();
    assert_eq!(solve(&mut s, Start::Cold).iterations, 1);
}

#[test]
fn wrong_start_lengths_are_errors() {
    let mut solver = Solver::new(Hs71::default(), &Options::default()).unwrap();
    assert!(matches!(
        solver.solve(Start::WarmFromLast, None),
        Err(Error::StartDimension {
            what: "x",
            expected: 4,
            got: 0
        })
    ));
    assert!(matches!(
        solver.solve(Start::Primal(&[1.0; 3]), None),
        Err(Error::StartDimension { what: "x", .. })
    ));
    solve(&mut solver, Start::Cold);
    let mut bad = solver.solution().clone();
    bad.lambda.push(0.0);
    assert!(matches!(
        solver.solve(Start::Warm(&bad), None),
        Err(Error::StartDimension {
            what: "lambda",
            expected: 2,
            got: 3
        })
    ));
}

/// HS71 with replaced sparsity structures.
struct BadStructure {
    inner: Hs71,
    jac: Vec<(usize, usize)>,
    hess: Vec<(usize, usize)>,
}

impl freepush_ipopt::Problem for BadStructure {
    fn num_variables(&self) -> usize {
        4
    }
    fn num_constraints(&self) -> usize {
        2
    }
    fn variable_bounds(&self, l: &mut [f64], u: &mut [f64]) {
        self.inner.variable_bounds(l, u)
    }
    fn constraint_bounds(&self, l: &mut [f64], u: &mut [f64]) {
        self.inner.constraint_bounds(l, u)
    }
    fn initial_point(&self, x: &mut [f64]) {
        self.inner.initial_point(x)
    }
    fn objective(&mut self, x: &[f64], n: bool) -> Option<f64> {
        self.inner.objective(x, n)
    }
    fn objective_gradient(&mut self, x: &[f64], n: bool, g: &mut [f64]) -> bool {
        self.inner.objective_gradient(x, n, g)
    }
    fn constraints(&mut self, x: &[f64], n: bool, g: &mut [f64]) -> bool {
        self.inner.constraints(x, n, g)
    }
    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        self.jac.clone()
    }
    fn jacobian_values(&mut self, x: &[f64], n: bool, v: &mut [f64]) -> bool {
        self.inner.jacobian_values(x, n, v)
    }
    fn hessian_structure(&self) -> Vec<(usize, usize)> {
        self.hess.clone()
    }
    fn hessian_values(
        &mut self,
        x: &[f64],
        n: bool,
        o: f64,
        l: &[f64],
        nl: bool,
        v: &mut [f64],
    ) -> bool {
        self.inner.hessian_values(x, n, o, l, nl, v)
    }
}

#[test]
fn invalid_structures_are_rejected() {
    use freepush_ipopt::Problem as _;
    let good = Hs71::default();
    let (jac, hess) = (good.jacobian_structure(), good.hessian_structure());
    let mut upper = hess.clone();
    upper[1] = (0, 1);
    let cases = [
        (vec![(2, 0)], hess.clone(), "outside 2x4"),
        (vec![(0, 4)], hess.clone(), "outside 2x4"),
        (jac.clone(), vec![(4, 0)], "outside 4x4"),
        (jac.clone(), upper, "above the diagonal"),
    ];
    for (jac, hess, expected) in cases {
        let p = BadStructure {
            inner: Hs71::default(),
            jac,
            hess,
        };
        match Solver::new(p, &Options::default()) {
            Err(Error::InvalidProblem(msg)) => assert!(msg.contains(expected), "{msg}"),
            Err(e) => panic!("expected InvalidProblem, got {e:?}"),
            Ok(_) => panic!("accepted a bad structure ({expected})"),
        }
    }
    // The good structures through the same wrapper solve HS71.
    let p = BadStructure {
        inner: Hs71::default(),
        jac,
        hess,
    };
    let mut solver = Solver::new(p, &Options::default()).unwrap();
    let r = solver.solve(Start::Cold, None).unwrap();
    assert_eq!(r.status, Status::Converged);
    assert_close(&solver.solution().x, &X_STAR, 1e-6);
}

#[test]
fn solver_is_send_and_solves_serialize() {
    fn assert_send<T: Send>() {}
    assert_send::<Solver<Hs71>>();
    let handles: Vec<_> = (0..3)
        .map(|i| {
            let problem = Hs71 {
                probe_overlap: true,
                ..Default::default()
            };
            let mut solver = Solver::new(problem, &Options::default()).unwrap();
            std::thread::spawn(move || {
                for k in 0..20 {
                    solver.problem_mut().sum_sq = 40.0 + 0.01 * f64::from(i * 20 + k);
                    let start = if k == 0 {
                        Start::Cold
                    } else {
                        Start::WarmFromLast
                    };
                    let r = solver.solve(start, None).unwrap();
                    assert_eq!(r.status, Status::Converged, "{r:?}");
                }
                solver.solution().x.clone()
            })
        })
        .collect();
    for h in handles {
        let x = h.join().unwrap();
        assert_eq!(x.len(), 4);
    }
}

/// min (x₀ − 1)² + (x₁ − 2)² s.t. c·x₀ + x₁ = b, x free: a constraint Jacobian that depends
/// on the parameter `c`, which a caller may change between solves, and a count of its
/// evaluations.
struct TiltedLine {
    c: f64,
    b: f64,
    jacobian_evals: usize,
}

impl TiltedLine {
    /// The optimum: the projection of (1, 2) on the line.
    fn optimum(&self) -> [f64; 2] {
        let t = (self.c + 2.0 - self.b) / (self.c * self.c + 1.0);
        [1.0 - t * self.c, 2.0 - t]
    }
}

impl freepush_ipopt::Problem for TiltedLine {
    fn num_variables(&self) -> usize {
        2
    }
    fn num_constraints(&self) -> usize {
        1
    }
    fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower.fill(f64::NEG_INFINITY);
        upper.fill(f64::INFINITY);
    }
    fn constraint_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower[0] = self.b;
        upper[0] = self.b;
    }
    fn initial_point(&self, x: &mut [f64]) {
        x.fill(0.0);
    }
    fn objective(&mut self, x: &[f64], _: bool) -> Option<f64> {
        Some((x[0] - 1.0).powi(2) + (x[1] - 2.0).powi(2))
    }
    fn objective_gradient(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        g[0] = 2.0 * (x[0] - 1.0);
        g[1] = 2.0 * (x[1] - 2.0);
        true
    }
    fn constraints(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        g[0] = self.c * x[0] + x[1];
        true
    }
    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        vec![(0, 0), (0, 1)]
    }
    fn jacobian_values(&mut self, _: &[f64], _: bool, v: &mut [f64]) -> bool {
        self.jacobian_evals += 1;
        v[0] = self.c;
        v[1] = 1.0;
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
fn the_jacobian_is_evaluated_once_per_point_and_never_reused_across_solves() {
    let problem = TiltedLine {
        c: 1.0,
        b: 1.0,
        jacobian_evals: 0,
    };
    let mut solver = Solver::new(problem, &Options::default()).unwrap();
    let mut start = vec![0.5, 0.5];
    for c in [1.0, 3.0, -2.0] {
        solver.problem_mut().c = c;
        solver.problem_mut().jacobian_evals = 0;
        // Each solve starts where the one before ended. With no variable bounds Ipopt does
        // not push that point, so its first Jacobian is asked for at exactly the point of the
        // last one of the solve before, which belongs to another line: kept across solves, it
        // would end this one off its line.
        let report = solver.solve(Start::Primal(&start), None).unwrap();
        start.clone_from(&solver.solution().x);
        assert_eq!(report.status, Status::Converged, "c = {c}: {report:?}");
        assert_close(&solver.solution().x, &solver.problem().optimum(), 1e-6);
        // Ipopt asks for the Jacobian at its starting point twice (its scaling, then the
        // first iterate) and once per iterate after it: one evaluation per iterate.
        let iterates = report.iterations as usize + 1;
        let evals = solver.problem().jacobian_evals;
        assert!(
            evals <= iterates,
            "c = {c}: {evals} evaluations for {iterates} iterates"
        );
    }
}
