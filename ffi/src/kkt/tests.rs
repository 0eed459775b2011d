//! The factorisation against a dense symmetric eigendecomposition (nalgebra): inertia and
//! the residual of a solve, on KKT-shaped matrices and on random block-banded ones.

use super::*;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use proptest::prelude::*;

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

/// Negative eigenvalues and the smallest |λ| over the largest (0 for a zero matrix).
fn inertia(d: &DMatrix<f64>) -> (usize, f64) {
    let eig = SymmetricEigen::new(d.clone()).eigenvalues;
    let max = eig.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let min = eig.iter().fold(f64::INFINITY, |m, x| m.min(x.abs()));
    let conditioning = if max > 0.0 { min / max } else { 0.0 };
    (eig.iter().filter(|&&x| x < 0.0).count(), conditioning)
}

/// Relative residual of `x` for `A x = b`, as Ipopt measures it (max norms).
fn residual(d: &DMatrix<f64>, x: &[f64], b: &[f64]) -> f64 {
    let xv = DVector::from_column_slice(x);
    let bv = DVector::from_column_slice(b);
    let r = d * &xv - &bv;
    let norm_a = d.abs().row_sum().max();
    r.amax() / (norm_a * xv.amax() + bv.amax())
}

/// Checks one matrix: a factor's inertia and residual against the dense reference, or that
/// a matrix reported singular is (numerically) singular.
fn check(m: &SymmetricTriplets, settings: &PivotSettings, max_residual: f64) -> Option<Factor> {
    let d = dense(m);
    let (neg, conditioning) = inertia(&d);
    match factorize(m, settings).expect("valid pattern") {
        None => {
            assert!(
                conditioning < 1e-9,
                "reported singular, but min |λ| / max |λ| = {conditioning:e}"
            );
            None
        }
        Some(f) => {
            if conditioning > 1e-10 {
                assert_eq!(f.negative_eigenvalues, neg, "inertia");
            }
            let b: Vec<f64> = (0..m.n).map(|i| ((i * 7919) % 13) as f64 - 6.0).collect();
            let mut x = b.clone();
            f.solve(&mut x);
            if conditioning > 1e-8 {
                let r = residual(&d, &x, &b);
                assert!(r <= max_residual, "residual {r:e}");
            }
            Some(f)
        }
    }
}

/// A small deterministic generator (no dependence on proptest's for the fixed tests).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

/// The KKT matrix of a discrete-time OCP as Ipopt lays it out, `[x | s | c | d]`: stage
/// variables (nx states, nu controls per stage) with an indefinite block-diagonal Hessian
/// plus `delta_w`, slacks with barrier terms Σ, the dynamics rows
/// `x_{k+1} - A x_k - B u_k` with `-delta_c` on the diagonal, and one inequality row per stage
/// on the controls. Entries are given from the upper triangle, with a duplicated diagonal.
fn ocp_kkt(
    stages: usize,
    nx: usize,
    nu: usize,
    delta_w: f64,
    delta_c: f64,
    seed: u64,
) -> SymmetricTriplets {
    let mut g = Lcg(seed);
    let nv = nx + nu;
    let n_x = stages * nv + nx;
    let n_s = stages;
    let n_c = stages * nx;
    let n_d = stages;
    let n = n_x + n_s + n_c + n_d;
    let (mut rows, mut cols, mut values) = (vec![], vec![], vec![]);
    let mut put = |i: usize, j: usize, v: f64| {
        // Upper triangle, as a caller may give it.
        rows.push(i.min(j));
        cols.push(i.max(j));
        values.push(v);
    };
    let var = |k: usize, i: usize| k * nv + i;
    for k in 0..=stages {
        let size = if k == stages { nx } else { nv };
        for i in 0..size {
            put(var(k, i), var(k, i), 0.5 + g.next() + delta_w);
            put(var(k, i), var(k, i), 0.0);
            for j in 0..i {
                put(var(k, i), var(k, j), 0.3 * g.next());
            }
        }
    }
    for k in 0..stages {
        let s = n_x + k;
        let d = n_x + n_s + n_c + k;
        put(s, s, 10f64.powf(3.0 * g.next()));
        put(d, s, -1.0);
        put(d, d, -delta_c);
        for i in 0..nu {
            put(d, var(k, nx + i), g.next());
        }
        for r in 0..nx {
            let c = n_x + n_s + k * nx + r;
            put(c, c, -delta_c);
            put(c, var(k + 1, r), 1.0);
            for j in 0..nv {
                put(c, var(k, j), -0.5 * g.next());
            }
        }
    }
    SymmetricTriplets {
        n,
        rows,
        cols,
        values,
    }
}

fn ipopt_settings(threshold: f64) -> PivotSettings {
    PivotSettings::with_threshold(threshold)
}

#[test]
fn ocp_shaped_kkt_matrices_have_the_reference_inertia() {
    for seed in 0..20 {
        for &(dw, dc) in &[(0.0, 0.0), (1e-4, 0.0), (1.0, 1e-8), (0.0, 1e-6)] {
            for &u in &[1e-8, 1e-4, 0.1] {
                let m = ocp_kkt(12, 4, 2, dw, dc, seed);
                let f = check(&m, &ipopt_settings(u), 1e-10);
                if let Some(f) = f {
                    // A band solver: the front stays near two stages, never the whole matrix.
                    assert!(f.max_front <= 40, "front {}", f.max_front);
                }
            }
        }
    }
}

#[test]
fn dependent_constraints_are_singular_and_regularised_ones_are_not() {
    let mut m = ocp_kkt(6, 3, 1, 0.0, 0.0, 7);
    // Make the second dynamics row of stage 2 a copy of the first: the Jacobian loses rank.
    let n_x = 6 * 4 + 3;
    let (c1, c2) = (n_x + 6 + 2 * 3, n_x + 6 + 2 * 3 + 1);
    let copied: Vec<(usize, usize, f64)> = (0..m.values.len())
        .filter(|&k| (m.rows[k] == c1 || m.cols[k] == c1) && m.rows[k] != m.cols[k])
        .map(|k| {
            let other = if m.rows[k] == c1 {
                m.cols[k]
            } else {
                m.rows[k]
            };
            (c2, other, m.values[k])
        })
        .collect();
    let keep: Vec<usize> = (0..m.values.len())
        .filter(|&k| !((m.rows[k] == c2 || m.cols[k] == c2) && m.rows[k] != m.cols[k]))
        .collect();
    let mut out = SymmetricTriplets {
        n: m.n,
        rows: keep.iter().map(|&k| m.rows[k]).collect(),
        cols: keep.iter().map(|&k| m.cols[k]).collect(),
        values: keep.iter().map(|&k| m.values[k]).collect(),
    };
    for (i, j, v) in copied {
        out.rows.push(i);
        out.cols.push(j);
        out.values.push(v);
    }
    m = out;
    assert!(factorize(&m, &ipopt_settings(1e-8)).unwrap().is_none());
    // With -δc on the constraint block (what Ipopt does next) it factors, with the inertia
    // of the reference.
    let n_c_start = n_x + 6;
    for k in 0..m.values.len() {
        if m.rows[k] == m.cols[k] && m.rows[k] >= n_c_start && m.rows[k] < n_c_start + 18 {
            m.values[k] -= 1e-8;
        }
    }
    assert!(check(&m, &ipopt_settings(1e-8), 1e-6).is_some());
}

#[test]
fn a_zero_matrix_is_singular_and_a_diagonal_one_is_exact() {
    let zero = SymmetricTriplets {
        n: 3,
        rows: vec![0, 1, 2],
        cols: vec![0, 1, 2],
        values: vec![0.0; 3],
    };
    assert!(factorize(&zero, &ipopt_settings(1e-8)).unwrap().is_none());
    let diag = SymmetricTriplets {
        n: 3,
        rows: vec![0, 1, 2, 1],
        cols: vec![0, 1, 2, 1],
        values: vec![2.0, -1.0, -3.0, -1.0],
    };
    let f = factorize(&diag, &ipopt_settings(1e-8)).unwrap().unwrap();
    assert_eq!(f.negative_eigenvalues, 2);
    let mut x = vec![2.0, 2.0, 3.0];
    f.solve(&mut x);
    assert_eq!(x, vec![1.0, -1.0, -1.0]);
}

/// A 2×2 saddle [[0, 1], [1, 0]] needs a 2×2 pivot; [[ε, 1], [1, 0]] with a tiny ε a
/// rising threshold must not take ε as a 1×1 pivot.
#[test]
fn saddle_points_take_two_by_two_pivots() {
    for eps in [0.0, 1e-12, 1e-3] {
        let m = SymmetricTriplets {
            n: 2,
            rows: vec![0, 1, 1],
            cols: vec![0, 0, 1],
            values: vec![eps, 1.0, 0.0],
        };
        for u in [1e-8, 1e-4, 0.5] {
            let f = check(&m, &ipopt_settings(u), 1e-14).expect("non-singular");
            assert_eq!(f.negative_eigenvalues, 1);
        }
    }
}

/// A random symmetric matrix with non-zeros only within `band` of the diagonal (some of them
/// zero, including diagonal ones), its variables relabelled by a random permutation.
fn banded(
    n: usize,
    band: usize,
    values: &[f64],
    keep: &[bool],
    perm: &[usize],
) -> SymmetricTriplets {
    let (mut rows, mut cols, mut vals) = (vec![], vec![], vec![]);
    let mut k = 0;
    for i in 0..n {
        for j in i.saturating_sub(band)..=i {
            if keep[k % keep.len()] {
                rows.push(perm[i]);
                cols.push(perm[j]);
                vals.push(values[k % values.len()]);
            }
            k += 1;
        }
    }
    SymmetricTriplets {
        n,
        rows,
        cols,
        values: vals,
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn random_band_matrices_match_the_dense_reference(
        n in 1usize..40,
        band in 0usize..6,
        values in prop::collection::vec(-1.0f64..1.0, 64),
        keep in prop::collection::vec(prop::bool::weighted(0.7), 37),
        seed in any::<u64>(),
        threshold in prop::sample::select(vec![1e-8, 1e-4, 0.1, 0.5]),
    ) {
        let mut perm: Vec<usize> = (0..n).collect();
        let mut g = Lcg(seed);
        for i in (1..n).rev() {
            let j = ((g.next() + 1.0) * 0.5 * (i + 1) as f64) as usize;
            perm.swap(i, j.min(i));
        }
        let m = banded(n, band, &values, &keep, &perm);
        check(&m, &ipopt_settings(threshold), 1e-9);
    }
}

#[test]
fn the_avx2_copy_gives_the_baseline_factor_to_the_bit() {
    if !use_avx2() {
        eprintln!("this CPU has no AVX2: only the baseline copy exists to test");
        return;
    }
    let one_based = |v: &[usize]| -> Vec<i32> { v.iter().map(|&i| i as i32 + 1).collect() };
    for seed in 0..10 {
        for &(dw, dc) in &[(0.0, 0.0), (1.0, 1e-8)] {
            let m = ocp_kkt(12, 4, 2, dw, dc, seed);
            let settings = ipopt_settings(1e-4);
            let an = Analysis::new(m.n, &one_based(&m.rows), &one_based(&m.cols)).unwrap();
            let (mut base, mut wide) = (Workspace::new(), Workspace::new());
            let b = base.factor_inlined(&an, &m.values, &settings);
            // SAFETY: the CPU has AVX2 (checked above).
            let w = unsafe { wide.factor_avx2(&an, &m.values, &settings) };
            assert_eq!(w, b);
            assert_eq!(wide.ints, base.ints);
            assert_eq!(wide.reals, base.reals);
        }
    }
}
