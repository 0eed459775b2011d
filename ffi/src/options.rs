//! Typed Ipopt options.

use crate::Error;

/// How the Hessian of the Lagrangian is obtained.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HessianMode {
    /// [`Problem::hessian_values`](crate::Problem::hessian_values) is called (Ipopt's
    /// `hessian_approximation exact`).
    #[default]
    Exact,
    /// L-BFGS approximation (`hessian_approximation limited-memory`); the problem's Hessian
    /// methods are never called.
    LimitedMemory,
}

/// Barrier parameter update strategy (Ipopt's `mu_strategy`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MuStrategy {
    /// Fiacco-McCormick, Ipopt's default. Most predictable with warm starts.
    #[default]
    Monotone,
    /// Mehrotra-style adaptive update.
    Adaptive,
}

/// Which sparse symmetric indefinite solver factors Ipopt's KKT systems.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LinearSolver {
    /// MUMPS, as Debian's Ipopt is built (`linear_solver mumps`).
    #[default]
    Mumps,
    /// Our band-following frontal LDLᵀ ([`crate::kkt`]), registered as Ipopt's MA27
    /// (`linear_solver ma27`, `linear_system_scaling none`: Ipopt would otherwise load HSL's
    /// MC19 for MA27, which Debian does not ship).
    Structured,
}

/// A raw Ipopt option value for [`Options::extra`]. The variant must match the option's type in
/// Ipopt: e.g. `max_iter` is an `Int`, `tol` a `Num`, `linear_solver` a `Str`.
#[derive(Clone, Debug, PartialEq)]
pub enum OptionValue {
    Str(String),
    Int(i32),
    Num(f64),
}

impl std::fmt::Display for OptionValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            OptionValue::Str(s) => f.write_str(s),
            OptionValue::Int(i) => write!(f, "{i}"),
            OptionValue::Num(x) => write!(f, "{x:e}"),
        }
    }
}

/// Solver options. They are applied once, in [`Solver::new`](crate::Solver::new); changing an
/// `Options` value afterwards has no effect on an existing solver.
#[derive(Clone, Debug)]
pub struct Options {
    /// Ipopt `tol`: desired (scaled) overall NLP error. Default `1e-8`. Must be > 0.
    pub tol: f64,
    /// Ipopt `acceptable_tol`. Default `1e-6`. Must be > 0.
    pub acceptable_tol: f64,
    /// Ipopt `acceptable_iter`: consecutive acceptable iterations before stopping with
    /// [`Status::Acceptable`](crate::Status::Acceptable); 0 disables. Default `15`.
    pub acceptable_iter: u32,
    /// Ipopt `max_iter`. Default `3000`. At most `i32::MAX`.
    pub max_iter: u32,
    /// Ipopt `print_level`, 0..=12. Default `0` (silent). Output goes to the C `stdout`, which
    /// the Rust test harness does not capture. The start-up banner is always suppressed
    /// (`sb yes`).
    pub print_level: u8,
    /// Exact or limited-memory Hessian. Default [`HessianMode::Exact`].
    pub hessian: HessianMode,
    /// Default [`MuStrategy::Monotone`].
    pub mu_strategy: MuStrategy,
    /// Default [`LinearSolver::Mumps`].
    pub linear_solver: LinearSolver,
    /// Initial barrier parameter for [`Start::Cold`](crate::Start::Cold) and
    /// [`Start::Primal`](crate::Start::Primal) solves. Default `0.1` (Ipopt's default). Must be > 0.
    pub mu_init: f64,
    /// Initial barrier parameter for warm-started solves. A warm start only pays off if the
    /// barrier parameter starts near the value it had at the end of the previous solve; with
    /// Ipopt's `0.1` the first iterations pull the iterate back to the central path. Default
    /// `1e-6`. Must be > 0.
    pub warm_start_mu_init: f64,
    /// Ipopt `warm_start_bound_push`; also used for `warm_start_bound_frac`,
    /// `warm_start_slack_bound_push` and `warm_start_slack_bound_frac` (override those through
    /// [`Options::extra`]). How far a warm-start point is pushed inside its bounds.
    /// Default `1e-6`. Must be > 0 (and <= 0.5 for the `_frac` options).
    pub warm_start_bound_push: f64,
    /// Ipopt `warm_start_mult_bound_push`: how far warm-start bound multipliers are pushed away
    /// from zero. Default `1e-6`. Must be > 0.
    pub warm_start_mult_bound_push: f64,
    /// Raw escape hatch, applied after (so overriding) the typed fields above. Names Ipopt
    /// rejects, or values of the wrong type or out of range, make
    /// [`Solver::new`](crate::Solver::new) fail with [`Error::InvalidOption`].
    /// `warm_start_init_point`, `mu_init` and `warm_start_same_structure` are set per solve by
    /// the solver and are refused here ([`Error::ReservedOption`]).
    pub extra: Vec<(String, OptionValue)>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            tol: 1e-8,
            acceptable_tol: 1e-6,
            acceptable_iter: 15,
            max_iter: 3000,
            print_level: 0,
            hessian: HessianMode::Exact,
            mu_strategy: MuStrategy::Monotone,
            linear_solver: LinearSolver::Mumps,
            mu_init: 0.1,
            warm_start_mu_init: 1e-6,
            warm_start_bound_push: 1e-6,
            warm_start_mult_bound_push: 1e-6,
            extra: Vec::new(),
        }
    }
}

/// Initial pivot tolerance of [`LinearSolver::Structured`] (Ipopt's `ma27_pivtol`; override
/// it through [`Options::extra`]). On KKT matrices recorded from the OCP's steps the worst
/// relative residual was 1.9e-7 at Ipopt's default 1e-8 and 3.0e-16 at 1e-2
/// (docs/decisions/kkt-solver.md, "Pivot tolerance").
pub const STRUCTURED_PIVOT_TOLERANCE: f64 = 1e-2;

/// Options the solver sets itself before each solve, depending on the [`Start`](crate::Start).
pub(crate) const RESERVED: [&str; 3] = [
    "warm_start_init_point",
    "mu_init",
    "warm_start_same_structure",
];

impl Options {
    /// Checks the typed fields (Ipopt itself checks [`Options::extra`] when the solver is
    /// created). Called by [`Solver::new`](crate::Solver::new).
    pub fn validate(&self) -> Result<(), Error> {
        fn positive(name: &str, v: f64) -> Result<(), Error> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(invalid(name, v))
            }
        }
        fn invalid(name: &str, v: impl std::fmt::Display) -> Error {
            Error::InvalidOption {
                name: name.to_owned(),
                value: v.to_string(),
            }
        }
        positive("tol", self.tol)?;
        positive("acceptable_tol", self.acceptable_tol)?;
        positive("mu_init", self.mu_init)?;
        positive("warm_start_mu_init", self.warm_start_mu_init)?;
        positive("warm_start_bound_push", self.warm_start_bound_push)?;
        if self.warm_start_bound_push > 0.5 {
            // It doubles as warm_start_bound_frac, which Ipopt bounds by 0.5.
            return Err(invalid("warm_start_bound_push", self.warm_start_bound_push));
        }
        positive(
            "warm_start_mult_bound_push",
            self.warm_start_mult_bound_push,
        )?;
        if i32::try_from(self.max_iter).is_err() {
            return Err(invalid("max_iter", self.max_iter));
        }
        if i32::try_from(self.acceptable_iter).is_err() {
            return Err(invalid("acceptable_iter", self.acceptable_iter));
        }
        if self.print_level > 12 {
            return Err(invalid("print_level", self.print_level));
        }
        for (name, value) in &self.extra {
            if RESERVED.contains(&name.as_str()) {
                return Err(Error::ReservedOption { name: name.clone() });
            }
            let bad_str = matches!(value, OptionValue::Str(s) if s.contains('\0'));
            if name.is_empty() || name.contains('\0') || bad_str {
                return Err(invalid(name, value));
            }
        }
        Ok(())
    }

    /// The full list handed to Ipopt at creation, in order.
    pub(crate) fn to_ipopt(&self) -> Vec<(String, OptionValue)> {
        use OptionValue::{Int, Num, Str};
        let s = |v: &str| Str(v.to_owned());
        let mut list = vec![
            ("sb".to_owned(), s("yes")),
            ("print_level".to_owned(), Int(i32::from(self.print_level))),
            ("tol".to_owned(), Num(self.tol)),
            ("acceptable_tol".to_owned(), Num(self.acceptable_tol)),
            (
                "acceptable_iter".to_owned(),
                Int(self.acceptable_iter as i32),
            ),
            ("max_iter".to_owned(), Int(self.max_iter as i32)),
            (
                "hessian_approximation".to_owned(),
                s(match self.hessian {
                    HessianMode::Exact => "exact",
                    HessianMode::LimitedMemory => "limited-memory",
                }),
            ),
            (
                "mu_strategy".to_owned(),
                s(match self.mu_strategy {
                    MuStrategy::Monotone => "monotone",
                    MuStrategy::Adaptive => "adaptive",
                }),
            ),
        ];
        match self.linear_solver {
            LinearSolver::Mumps => list.push(("linear_solver".to_owned(), s("mumps"))),
            LinearSolver::Structured => {
                list.push(("linear_solver".to_owned(), s("ma27")));
                list.push(("linear_system_scaling".to_owned(), s("none")));
                // Ipopt's MA27 default of 1e-8 lets the frontal order keep pivots that grow
                // the factor: on the OCP's KKT matrices (condition ~1e4) the relative
                // residual was up to 5e-8 with 1e-8, 1e-14 with 1e-4 and 1e-17 with 1e-2,
                // for a front of 29, 31 and 32 (docs/decisions/kkt-solver.md). Ipopt raises
                // it from here towards the maximum when it wants a more accurate factor.
                list.push(("ma27_pivtol".to_owned(), Num(STRUCTURED_PIVOT_TOLERANCE)));
                list.push(("ma27_pivtolmax".to_owned(), Num(0.5)));
            }
        }
        for name in [
            "warm_start_bound_push",
            "warm_start_bound_frac",
            "warm_start_slack_bound_push",
            "warm_start_slack_bound_frac",
        ] {
            list.push((name.to_owned(), Num(self.warm_start_bound_push)));
        }
        list.push((
            "warm_start_mult_bound_push".to_owned(),
            Num(self.warm_start_mult_bound_push),
        ));
        list.extend(self.extra.iter().cloned());
        list
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid() {
        Options::default().validate().unwrap();
    }

    #[test]
    fn validate_rejects_bad_typed_values() {
        let cases: Vec<(&str, Options)> = vec![
            (
                "tol",
                Options {
                    tol: -1.0,
                    ..Default::default()
                },
            ),
            (
                "tol",
                Options {
                    tol: f64::NAN,
                    ..Default::default()
                },
            ),
            (
                "acceptable_tol",
                Options {
                    acceptable_tol: 0.0,
                    ..Default::default()
                },
            ),
            (
                "max_iter",
                Options {
                    max_iter: u32::MAX,
                    ..Default::default()
                },
            ),
            (
                "print_level",
                Options {
                    print_level: 13,
                    ..Default::default()
                },
            ),
            (
                "warm_start_bound_push",
                Options {
                    warm_start_bound_push: 0.7,
                    ..Default::default()
                },
            ),
            (
                "warm_start_mult_bound_push",
                Options {
                    warm_start_mult_bound_push: 0.0,
                    ..Default::default()
                },
            ),
            (
                "warm_start_mu_init",
                Options {
                    warm_start_mu_init: f64::INFINITY,
                    ..Default::default()
                },
            ),
        ];
        for (field, opts) in cases {
            match opts.validate() {
                Err(Error::InvalidOption { name, .. }) => assert_eq!(name, field),
                other => panic!("{field}: expected InvalidOption, got {other:?}"),
            }
        }
    }

    #[test]
    fn validate_rejects_reserved_and_malformed_extras() {
        let opts = Options {
            extra: vec![("mu_init".into(), OptionValue::Num(1e-3))],
            ..Default::default()
        };
        assert!(matches!(
            opts.validate(),
            Err(Error::ReservedOption { name }) if name == "mu_init"
        ));
        let opts = Options {
            extra: vec![("linear_solver".into(), OptionValue::Str("mu\0mps".into()))],
            ..Default::default()
        };
        assert!(matches!(
            opts.validate(),
            Err(Error::InvalidOption { name, .. }) if name == "linear_solver"
        ));
    }
}
