//! A small receding-horizon problem shaped like the real one (point mass, horizon N, a
//! non-convex obstacle constraint, initial state as equality constraints that change every
//! solve) to compare cold, primal and warm starts over an MPC run.
//!
//! `cargo test --release -p freepush-ipopt --test mpc_like -- --nocapture` prints timings.

use freepush_ipopt::{Options, Problem, Solution, SolveReport, Solver, Start, Status};
use std::time::Duration;

const NX: usize = 4; // px, py, vx, vy
const NU: usize = 2; // ax, ay
const NS: usize = NX + NU;

struct PointMass {
    horizon: usize,
    dt: f64,
    x0: [f64; NX],
    target: [f64; 2],
    obstacle: [f64; 2],
    radius: f64,
    u_max: f64,
}

impl PointMass {
    fn new(horizon: usize) -> Self {
        PointMass {
            horizon,
            dt: 0.1,
            x0: [0.0; NX],
            target: [4.0, 0.0],
            obstacle: [2.0, 0.1],
            radius: 0.5,
            u_max: 2.0,
        }
    }
    fn s(&self, k: usize, i: usize) -> usize {
        NS * k + i
    }
    fn n(&self) -> usize {
        NS * self.horizon + NX
    }
    fn weight(&self, k: usize) -> f64 {
        if k == self.horizon {
            10.0
        } else {
            1.0
        }
    }
    /// Shifts a solution one stage forward in time (the last stage is kept as it was).
    fn shift(&self, from: &Solution, to: &mut Solution) {
        let n = self.horizon;
        for (src, dst) in [
            (&from.x, &mut to.x),
            (&from.z_lower, &mut to.z_lower),
            (&from.z_upper, &mut to.z_upper),
        ] {
            dst.clone_from(src);
            dst.copy_within(NS..NS * n, 0);
        }
        // Constraint multipliers: [initial state NX | dynamics NX * N | obstacle N].
        to.lambda.clone_from(&from.lambda);
        to.lambda.copy_within(2 * NX..NX + NX * n, NX);
        let o = NX + NX * n;
        to.lambda.copy_within(o + 1..o + n, o);
    }
}

impl Problem for PointMass {
    fn num_variables(&self) -> usize {
        self.n()
    }
    fn num_constraints(&self) -> usize {
        NX + NX * self.horizon + self.horizon
    }
    fn variable_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower.fill(f64::NEG_INFINITY);
        upper.fill(f64::INFINITY);
        for k in 0..self.horizon {
            for i in NX..NS {
                lower[self.s(k, i)] = -self.u_max;
                upper[self.s(k, i)] = self.u_max;
            }
        }
    }
    fn constraint_bounds(&self, lower: &mut [f64], upper: &mut [f64]) {
        lower[..NX].copy_from_slice(&self.x0);
        upper[..NX].copy_from_slice(&self.x0);
        let dyn_end = NX + NX * self.horizon;
        lower[NX..dyn_end].fill(0.0);
        upper[NX..dyn_end].fill(0.0);
        lower[dyn_end..].fill(self.radius * self.radius);
        upper[dyn_end..].fill(f64::INFINITY);
    }
    fn initial_point(&self, x: &mut [f64]) {
        x.fill(0.0);
        for k in 0..=self.horizon {
            let t = k as f64 / self.horizon as f64;
            for i in 0..2 {
                x[self.s(k, i)] = (1.0 - t) * self.x0[i] + t * self.target[i];
            }
        }
    }
    fn objective(&mut self, x: &[f64], _: bool) -> Option<f64> {
        let mut f = 0.0;
        for k in 0..=self.horizon {
            for i in 0..2 {
                f += self.weight(k) * (x[self.s(k, i)] - self.target[i]).powi(2);
            }
            if k < self.horizon {
                f += 0.1 * (x[self.s(k, 4)].powi(2) + x[self.s(k, 5)].powi(2));
            } else {
                f += x[self.s(k, 2)].powi(2) + x[self.s(k, 3)].powi(2);
            }
        }
        Some(f)
    }
    fn objective_gradient(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        g.fill(0.0);
        for k in 0..=self.horizon {
            for i in 0..2 {
                g[self.s(k, i)] = 2.0 * self.weight(k) * (x[self.s(k, i)] - self.target[i]);
            }
            if k < self.horizon {
                for i in 4..6 {
                    g[self.s(k, i)] = 0.2 * x[self.s(k, i)];
                }
            } else {
                for i in 2..4 {
                    g[self.s(k, i)] = 2.0 * x[self.s(k, i)];
                }
            }
        }
        true
    }
    fn constraints(&mut self, x: &[f64], _: bool, g: &mut [f64]) -> bool {
        for i in 0..NX {
            g[i] = x[self.s(0, i)];
        }
        for k in 0..self.horizon {
            let r = NX + NX * k;
            for i in 0..2 {
                g[r + i] = x[self.s(k + 1, i)] - x[self.s(k, i)] - self.dt * x[self.s(k, i + 2)];
                g[r + i + 2] =
                    x[self.s(k + 1, i + 2)] - x[self.s(k, i + 2)] - self.dt * x[self.s(k, i + 4)];
            }
        }
        let o = NX + NX * self.horizon;
        for k in 1..=self.horizon {
            g[o + k - 1] = (x[self.s(k, 0)] - self.obstacle[0]).powi(2)
                + (x[self.s(k, 1)] - self.obstacle[1]).powi(2);
        }
        true
    }
    fn jacobian_structure(&self) -> Vec<(usize, usize)> {
        let mut e = Vec::new();
        for i in 0..NX {
            e.push((i, self.s(0, i)));
        }
        for k in 0..self.horizon {
            let r = NX + NX * k;
            for i in 0..NX {
                e.push((r + i, self.s(k + 1, i)));
                e.push((r + i, self.s(k, i)));
                e.push((r + i, self.s(k, i + 2)));
            }
        }
        let o = NX + NX * self.horizon;
        for k in 1..=self.horizon {
            e.push((o + k - 1, self.s(k, 0)));
            e.push((o + k - 1, self.s(k, 1)));
        }
        e
    }
    fn jacobian_values(&mut self, x: &[f64], _: bool, v: &mut [f64]) -> bool {
        let mut j = 0;
        let mut put = |val: f64| {
            v[j] = val;
            j += 1;
        };
        for _ in 0..NX {
            put(1.0);
        }
        for _ in 0..self.horizon {
            for _ in 0..NX {
                put(1.0);
                put(-1.0);
                put(-self.dt);
            }
        }
        for k in 1..=self.horizon {
            put(2.0 * (x[self.s(k, 0)] - self.obstacle[0]));
            put(2.0 * (x[self.s(k, 1)] - self.obstacle[1]));
        }
        true
    }
    fn hessian_structure(&self) -> Vec<(usize, usize)> {
        (0..self.n()).map(|j| (j, j)).collect()
    }
    fn hessian_values(
        &mut self,
        _x: &[f64],
        _: bool,
        obj: f64,
        lambda: &[f64],
        _: bool,
        v: &mut [f64],
    ) -> bool {
        v.fill(0.0);
        let o = NX + NX * self.horizon;
        for k in 0..=self.horizon {
            for i in 0..2 {
                v[self.s(k, i)] = obj * 2.0 * self.weight(k);
                if k >= 1 {
                    v[self.s(k, i)] += 2.0 * lambda[o + k - 1];
                }
            }
            if k < self.horizon {
                for i in 4..6 {
                    v[self.s(k, i)] = obj * 0.2;
                }
            } else {
                for i in 2..4 {
                    v[self.s(k, i)] = obj * 2.0;
                }
            }
        }
        true
    }
}

#[derive(Default)]
struct Stats {
    iterations: Vec<u32>,
    times: Vec<Duration>,
}

impl Stats {
    fn push(&mut self, r: &SolveReport) {
        assert!(r.status.is_success(), "{r:?}");
        self.iterations.push(r.iterations);
        self.times.push(r.solve_time);
    }
    fn summary(&self) -> String {
        let mut t = self.times.clone();
        t.sort();
        let its: u32 = self.iterations.iter().sum();
        format!(
            "mean iterations {:5.2}, max {:2}, solve time median {:?}, p90 {:?}, max {:?}",
            f64::from(its) / self.iterations.len() as f64,
            self.iterations.iter().max().unwrap(),
            t[t.len() / 2],
            t[t.len() * 9 / 10],
            t[t.len() - 1]
        )
    }
    fn mean_iterations(&self) -> f64 {
        f64::from(self.iterations.iter().sum::<u32>()) / self.iterations.len() as f64
    }
}

struct Run {
    first: SolveReport,
    cold: Stats,
    primal: Stats,
    warm: Stats,
    warm_unshifted: Stats,
}

/// Runs `steps` MPC steps; each step solves the same problem on four solvers, one per start.
fn run_mpc(horizon: usize, steps: usize, opts: &Options) -> Run {
    let mut cold = Solver::new(PointMass::new(horizon), opts).unwrap();
    let mut primal = Solver::new(PointMass::new(horizon), opts).unwrap();
    let mut warm = Solver::new(PointMass::new(horizon), opts).unwrap();
    let mut warm_unshifted = Solver::new(PointMass::new(horizon), opts).unwrap();
    let (mut s_cold, mut s_primal, mut s_warm, mut s_unshifted) = (
        Stats::default(),
        Stats::default(),
        Stats::default(),
        Stats::default(),
    );
    let mut shifted = Solution::default();
    let mut first = None;
    let mut x0 = [0.0; NX];
    for step in 0..steps {
        for s in [&mut cold, &mut primal, &mut warm, &mut warm_unshifted] {
            s.problem_mut().x0 = x0;
        }
        let r = cold.solve(Start::Cold, None).unwrap();
        if step == 0 {
            // Same problem, same start on all four; the first solve also builds Ipopt's objects.
            for s in [&mut primal, &mut warm, &mut warm_unshifted] {
                let r0 = s.solve(Start::Cold, None).unwrap();
                assert_eq!(r0.iterations, r.iterations);
            }
            first = Some(r);
        } else {
            s_cold.push(&r);
            warm.problem().shift(primal.solution(), &mut shifted);
            s_primal.push(&primal.solve(Start::Primal(&shifted.x), None).unwrap());
            warm.problem().shift(warm.solution(), &mut shifted);
            s_warm.push(&warm.solve(Start::Warm(&shifted), None).unwrap());
            s_unshifted.push(&warm_unshifted.solve(Start::WarmFromLast, None).unwrap());
        }
        // Apply the first control of the warm solver's plan, with a small disturbance.
        let x = &warm.solution().x;
        x0.copy_from_slice(&x[NS..NS + NX]);
        x0[0] += 0.01 * (step as f64).sin();
        x0[3] += 0.02 * (step as f64 * 0.7).cos();
    }
    Run {
        first: first.unwrap(),
        cold: s_cold,
        primal: s_primal,
        warm: s_warm,
        warm_unshifted: s_unshifted,
    }
}

#[test]
fn mpc_run_warm_beats_cold() {
    let horizon = 30;
    let run = run_mpc(horizon, 40, &Options::default());
    let n = NS * horizon + NX;
    let m = NX + NX * horizon + horizon;
    println!("point mass N={horizon}: n={n} m={m}");
    println!(
        "  first solve (builds Ipopt objects): {} iterations, {:?}",
        run.first.iterations, run.first.solve_time
    );
    println!("  cold                : {}", run.cold.summary());
    println!("  primal (shifted x)  : {}", run.primal.summary());
    println!("  warm (shifted)      : {}", run.warm.summary());
    println!("  warm (unshifted)    : {}", run.warm_unshifted.summary());
    assert_eq!(run.first.status, Status::Converged);
    let (w, c, p) = (
        run.warm.mean_iterations(),
        run.cold.mean_iterations(),
        run.primal.mean_iterations(),
    );
    assert!(w < c && w < p, "warm {w} cold {c} primal {p}");

    // What re-creating the Ipopt instance for every solve (the alternative to ReOptimizeTNLP)
    // would cost: creation + first solve, against a cold re-solve of the same problem.
    let t0 = std::time::Instant::now();
    let mut fresh = Solver::new(PointMass::new(horizon), &Options::default()).unwrap();
    let created = t0.elapsed();
    let first = fresh.solve(Start::Cold, None).unwrap();
    let again = fresh.solve(Start::Cold, None).unwrap();
    assert_eq!(first.iterations, again.iterations);
    println!(
        "  Solver::new {created:?}; first solve {:?} vs identical re-solve {:?} ({} iterations)",
        first.solve_time, again.solve_time, again.iterations
    );
}

/// Sweeps the warm-start settings (run explicitly; prints a table).
#[test]
#[ignore]
fn sweep_warm_start_settings() {
    for mu in [1e-1, 1e-3, 1e-4, 1e-5, 1e-6, 1e-8, 1e-9] {
        for push in [1e-3, 1e-6, 1e-9] {
            let opts = Options {
                warm_start_mu_init: mu,
                warm_start_bound_push: push,
                warm_start_mult_bound_push: push,
                ..Default::default()
            };
            let run = run_mpc(30, 40, &opts);
            println!(
                "mu_init {mu:.0e} push {push:.0e}: warm {} | unshifted {}",
                run.warm.summary(),
                run.warm_unshifted.summary()
            );
        }
    }
}
