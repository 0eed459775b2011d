//! Short snake-case names of the proto enum values (`HESSIAN_LIMITED_MEMORY`
//! → `limited_memory`, `SOLVE_STATUS_CONVERGED` → `converged`), derived
//! from the generated `as_str_name`, so that JSON, logs and the command
//! lines name every value the same way and a new value needs no new table.

use crate::v1 as pb;

/// A proto enum with the prefix its value names carry.
pub trait ShortName: Sized + Copy + 'static {
    /// `HESSIAN_` for `Hessian`.
    const PREFIX: &'static str;
    fn proto_name(self) -> &'static str;
    fn from_proto_name(name: &str) -> Option<Self>;
    /// Every value but `UNSPECIFIED`.
    fn values() -> &'static [Self];

    /// `limited_memory`.
    fn short_name(self) -> String {
        self.proto_name()
            .strip_prefix(Self::PREFIX)
            .unwrap_or(self.proto_name())
            .to_ascii_lowercase()
    }

    /// The value named `limited_memory` (never `unspecified`).
    fn from_short_name(name: &str) -> Option<Self> {
        if name.eq_ignore_ascii_case("unspecified") || name.contains(char::is_uppercase) {
            return None;
        }
        Self::from_proto_name(&format!("{}{}", Self::PREFIX, name.to_ascii_uppercase()))
    }

    /// `exact, limited_memory`, for error messages.
    fn short_names() -> String {
        Self::values()
            .iter()
            .map(|v| v.short_name())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

macro_rules! short_name {
    ($ty:ident, $prefix:literal, [$($value:ident),*]) => {
        impl ShortName for pb::$ty {
            const PREFIX: &'static str = $prefix;
            fn proto_name(self) -> &'static str {
                self.as_str_name()
            }
            fn from_proto_name(name: &str) -> Option<Self> {
                Self::from_str_name(name)
            }
            fn values() -> &'static [Self] {
                &[$(pb::$ty::$value),*]
            }
        }
    };
}

short_name!(Hessian, "HESSIAN_", [Exact, LimitedMemory]);
short_name!(FrictionModel, "FRICTION_MODEL_", [Tanh, Isotropic]);
short_name!(MpcMode, "MPC_MODE_", [Free, Stable]);
short_name!(LinearSolver, "LINEAR_SOLVER_", [Mumps, Structured]);
short_name!(
    SolveStatus,
    "SOLVE_STATUS_",
    [
        Converged,
        Acceptable,
        DeadlineReached,
        IterationLimit,
        Infeasible,
        Failed,
        ContactLost
    ]
);
short_name!(CommandSource, "COMMAND_SOURCE_", [Plan, PreviousPlan, Stop]);

/// The short name of the raw enum number `value`, `unknown` when it names
/// no value.
pub fn short_name_of<E: ShortName + TryFrom<i32>>(value: i32) -> String {
    E::try_from(value)
        .map(|v| v.short_name())
        .unwrap_or_else(|_| "unknown".into())
}

fn serialize<E: ShortName + TryFrom<i32>, S: serde::Serializer>(
    value: &i32,
    s: S,
) -> Result<S::Ok, S::Error> {
    match E::try_from(*value) {
        Ok(v) if *value != 0 => s.serialize_some(&v.short_name()),
        _ => s.serialize_none(),
    }
}

fn deserialize<'de, E: ShortName + Into<i32>, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<i32, D::Error> {
    let name: Option<String> = serde::Deserialize::deserialize(d)?;
    match name {
        None => Ok(0),
        Some(name) => E::from_short_name(&name).map(Into::into).ok_or_else(|| {
            serde::de::Error::custom(format!(
                "unknown value `{name}`, expected one of {}",
                E::short_names()
            ))
        }),
    }
}

macro_rules! serde_module {
    ($module:ident, $ty:ident) => {
        /// Serde for the raw enum field: its short name, or null when unset.
        pub mod $module {
            use super::pb;
            pub fn serialize<S: serde::Serializer>(v: &i32, s: S) -> Result<S::Ok, S::Error> {
                super::serialize::<pb::$ty, S>(v, s)
            }
            pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<i32, D::Error> {
                super::deserialize::<pb::$ty, D>(d)
            }
        }
    };
}

serde_module!(serde_hessian, Hessian);
serde_module!(serde_friction_model, FrictionModel);
serde_module!(serde_mpc_mode, MpcMode);
serde_module!(serde_linear_solver, LinearSolver);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_names_round_trip() {
        assert_eq!(pb::Hessian::LimitedMemory.short_name(), "limited_memory");
        assert_eq!(
            pb::SolveStatus::from_short_name("deadline_reached"),
            Some(pb::SolveStatus::DeadlineReached)
        );
        assert_eq!(pb::Hessian::from_short_name("unspecified"), None);
        assert_eq!(pb::Hessian::from_short_name("EXACT"), None);
        assert_eq!(pb::Hessian::short_names(), "exact, limited_memory");
        assert_eq!(
            pb::MpcMode::from_short_name("stable"),
            Some(pb::MpcMode::Stable)
        );
        assert_eq!(pb::MpcMode::short_names(), "free, stable");
        assert_eq!(short_name_of::<pb::CommandSource>(2), "previous_plan");
        assert_eq!(short_name_of::<pb::CommandSource>(99), "unknown");
        for v in pb::SolveStatus::values() {
            assert_eq!(pb::SolveStatus::from_short_name(&v.short_name()), Some(*v));
        }
    }

    #[test]
    fn config_json_keeps_unset_fields_unset() {
        let c: pb::Config =
            serde_json::from_str(r#"{"mpc": {"horizon": 20, "hessian": "limited_memory"}}"#)
                .unwrap();
        let m = c.mpc.as_ref().unwrap();
        assert_eq!(m.horizon, Some(20));
        assert_eq!(m.dt, None);
        assert_eq!(m.hessian, pb::Hessian::LimitedMemory as i32);
        assert!(c.robot.is_none());
        let e = serde_json::from_str::<pb::Config>(r#"{"mpc": {"hessian": "bfgs"}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("expected one of exact, limited_memory"), "{e}");
        assert!(serde_json::from_str::<pb::Config>(r#"{"mpc": {"horizn": 3}}"#).is_err());
    }
}
