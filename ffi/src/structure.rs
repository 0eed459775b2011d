//! When a re-solve may reuse Ipopt's problem structure (`warm_start_same_structure`).
//!
//! At every solve Ipopt 3.11 (`OrigIpoptNLP::InitializeStructures`) rebuilds its vector and
//! matrix spaces from the dimensions, the sparsity structures and the bounds (which variables
//! are fixed, `x_l == x_u`, and removed at their value; which bounds are finite; which
//! constraints are equalities), computes the NLP scaling (`DetermineScaling`: gradient-based by
//! default, from the objective gradient and the constraint Jacobian at the starting point), and
//! its linear solver redoes the symbolic analysis of the KKT matrix. With
//! `warm_start_same_structure yes` it keeps all of that from the last solve, scaling included,
//! and reads only the bounds' values and the starting point again.
//!
//! Keeping it is exact when nothing it derived would change: the dimensions and structures
//! never change for a [`crate::Solver`] (they are queried once); the bounds must be those of
//! the solve that built the structure, to the bit; and the scaling must be one that does not
//! depend on the point: none, or gradient-based at Ipopt's defaults where it is the identity
//! both when it was built and now, which it is when no entry of the objective gradient or of
//! the constraint Jacobian at the starting point exceeds `nlp_scaling_max_gradient` (100)
//! in magnitude (`GradientScaling::DetermineScalingParametersImpl` scales only then). The
//! solver evaluates both at the starting point before the solve to decide; the Jacobian is
//! memoised, so Ipopt's own evaluation there costs nothing more
//! (docs/decisions/kkt-solver.md, "Ipopt's per-solve set-up").

use crate::OptionValue;

/// Ipopt's default `nlp_scaling_max_gradient`: the gradient-based scaling leaves the objective
/// and the constraints unscaled when no gradient entry is larger.
pub(crate) const MAX_GRADIENT: f64 = 100.0;

/// What the NLP scaling of the options does, as far as reusing the structure goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ScalingPolicy {
    /// Gradient-based at Ipopt's defaults: the identity where [`identity_at`] says so.
    GradientBased,
    /// `nlp_scaling_method none`.
    None,
    /// Anything else set through `Options::extra` (another method, another cut-off or target,
    /// `obj_scaling_factor`): never reused.
    Other,
}

impl ScalingPolicy {
    pub(crate) fn of(extra: &[(String, OptionValue)]) -> ScalingPolicy {
        let mut policy = ScalingPolicy::GradientBased;
        for (name, value) in extra {
            policy = match (name.as_str(), value) {
                ("nlp_scaling_method", OptionValue::Str(m)) if m == "none" => ScalingPolicy::None,
                ("nlp_scaling_method", OptionValue::Str(m)) if m == "gradient-based" => {
                    ScalingPolicy::GradientBased
                }
                (n, _) if n.starts_with("nlp_scaling") || n == "obj_scaling_factor" => {
                    return ScalingPolicy::Other;
                }
                _ => policy,
            };
        }
        policy
    }
}

/// Whether gradient-based scaling at Ipopt's defaults is the identity for this objective
/// gradient and these constraint Jacobian values at the starting point (conservatively: it
/// also counts the columns of fixed variables, which Ipopt leaves out).
pub(crate) fn identity_at(gradient: &[f64], jacobian: &[f64]) -> bool {
    gradient
        .iter()
        .chain(jacobian)
        .all(|v| v.is_finite() && v.abs() <= MAX_GRADIENT)
}

/// The structure Ipopt holds: the bounds it was built for, whether its scaling is the
/// identity, and whether its linear solver has the structure too.
#[derive(Debug, Default)]
pub(crate) struct SameStructure {
    /// `x_l, x_u, g_l, g_u` of the solve that built it, concatenated.
    last: Vec<f64>,
    /// Whether that solve's scaling was the identity.
    identity: bool,
    /// Whether a solve since has factored a KKT matrix (taken a step): the linear solver
    /// learns its structure only then, and Ipopt refuses to keep a structure it does not have
    /// (`INVALID_WARMSTART` from `TSymLinearSolver`). A solve that ends at its starting point
    /// (converged there, or stopped by the deadline) factors nothing.
    factored: bool,
    /// Whether `last` describes the structure Ipopt holds now (a solve that built it completed).
    valid: bool,
}

impl SameStructure {
    /// Whether the coming solve, with these bounds and a scaling that is the identity at its
    /// starting point or not, may reuse the structure Ipopt holds.
    pub(crate) fn reusable(&self, bounds: [&[f64]; 4], identity: bool) -> bool {
        self.valid
            && self.factored
            && identity
            && self.identity
            && self.last.len() == bounds.iter().map(|b| b.len()).sum::<usize>()
            && bounds
                .iter()
                .flat_map(|b| b.iter())
                .zip(&self.last)
                .all(|(a, b)| a.to_bits() == b.to_bits())
    }

    /// After a solve with these bounds that returned `ipopt_status`: Ipopt built (or reused)
    /// its spaces for them only if the algorithm ran, which the statuses from
    /// `Maximum_CpuTime_Exceeded` (−4) to `Feasible_Point_Found` (6) say; any other status
    /// (invalid problem or option, an exception, an invalid number) forgets the structure, so
    /// the next solve rebuilds it.
    /// `reused` says whether the solve kept the structure (then it is unchanged), `identity`
    /// whether its scaling was the identity (what a rebuild computed), `iterations` how many
    /// steps it took.
    pub(crate) fn after_solve(
        &mut self,
        bounds: [&[f64]; 4],
        identity: bool,
        reused: bool,
        iterations: u32,
        ipopt_status: i32,
    ) {
        let completed = (-4..=6).contains(&ipopt_status);
        if completed && !reused {
            self.last.clear();
            for b in bounds {
                self.last.extend_from_slice(b);
            }
            self.identity = identity;
            self.factored = false;
        }
        self.factored |= completed && iterations > 0;
        self.valid = completed;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_solve_with_the_same_bounds_and_identity_scaling_after_a_completed_one_reuses() {
        let (xl, xu, gl, gu): (&[f64], &[f64], &[f64], &[f64]) =
            (&[0.0, 1.0], &[1.0, f64::INFINITY], &[0.0], &[0.0]);
        let b = [xl, xu, gl, gu];
        let mut s = SameStructure::default();
        assert!(!s.reusable(b, true), "nothing built yet");
        s.after_solve(b, true, false, 0, 0);
        assert!(!s.reusable(b, true), "built, but nothing factored");
        s.after_solve(b, true, true, 0, 0);
        assert!(!s.reusable(b, true), "still nothing factored");
        s.after_solve(b, true, false, 2, 0);
        assert!(s.reusable(b, true));
        assert!(
            !s.reusable(b, false),
            "a scaling that is not the identity now"
        );
        // Any change of a bound, even one that keeps every classification, rebuilds.
        assert!(!s.reusable([&[0.0, 1.5], xu, gl, gu], true));
        assert!(!s.reusable([xl, &[1.0, 1e30], gl, gu], true));
        assert!(!s.reusable([xl, xu, gl, &[f64::INFINITY]], true));
        assert!(!s.reusable([xl, xu, &[-0.0], gu], true), "to the bit");
        assert!(!s.reusable([xl, xu, &[], gu], true), "other sizes");
        // A solve that failed before (or while) building the structure forgets it.
        s.after_solve(b, true, false, 3, -11);
        assert!(!s.reusable(b, true));
        s.after_solve(b, true, false, 3, -1);
        assert!(s.reusable(b, true));
        // Built with a scaling that is not the identity: kept by no later solve.
        s.after_solve(b, false, false, 3, 0);
        assert!(!s.reusable(b, true));
        // A reusing solve leaves the structure as it was built, factored even if it took no
        // step itself.
        s.after_solve(b, true, false, 3, 0);
        s.after_solve(b, true, true, 0, 1);
        assert!(s.reusable(b, true));
    }

    #[test]
    fn the_scaling_is_the_identity_up_to_ipopt_s_cut_off() {
        assert!(identity_at(&[100.0, -3.0], &[-100.0, 0.5]));
        assert!(!identity_at(&[100.5], &[1.0]));
        assert!(!identity_at(&[1.0], &[-1e3]));
        assert!(!identity_at(&[f64::NAN], &[]));
        assert!(!identity_at(&[], &[f64::INFINITY]));
    }

    #[test]
    fn scaling_options_other_than_the_defaults_or_none_are_never_reused() {
        let opt = |n: &str, v: OptionValue| vec![(n.to_string(), v)];
        let s = |v: &str| OptionValue::Str(v.into());
        assert_eq!(ScalingPolicy::of(&[]), ScalingPolicy::GradientBased);
        let none = opt("nlp_scaling_method", s("none"));
        assert_eq!(ScalingPolicy::of(&none), ScalingPolicy::None);
        let grad = opt("nlp_scaling_method", s("gradient-based"));
        assert_eq!(ScalingPolicy::of(&grad), ScalingPolicy::GradientBased);
        for other in [
            opt("nlp_scaling_method", s("equilibration-based")),
            opt("nlp_scaling_method", s("user-scaling")),
            opt("nlp_scaling_max_gradient", OptionValue::Num(10.0)),
            opt("obj_scaling_factor", OptionValue::Num(2.0)),
        ] {
            assert_eq!(ScalingPolicy::of(&other), ScalingPolicy::Other, "{other:?}");
        }
        let unrelated = opt("max_iter", OptionValue::Int(3));
        assert_eq!(ScalingPolicy::of(&unrelated), ScalingPolicy::GradientBased);
    }
}
