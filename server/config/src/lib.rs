//! Every setting of freepush in one place: robot, object, MPC and session,
//! each with its documented default ([`Default`]), its range
//! (`validate()`, naming the field by its dotted path), its JSON form, and
//! the one checked conversion from the API's proto messages into domain
//! types ([`convert`]). The server, the client library and both command
//! lines take their settings from here; nothing here links a solver.
//!
//! The partial form of a configuration (what a request or a `--config`
//! file says, unset fields absent) is the proto message [`pb::Config`],
//! which also reads JSON; [`Config::from_proto`] fills in the defaults and
//! checks the result, and [`Config::to_proto`] gives the complete message
//! back.

pub mod adapt;
pub mod convert;
pub mod mpc;
/// Box paths, from their own crate (re-exported where they always were).
pub use freepush_path as path;

pub use adapt::AdaptationSettings;
pub use convert::ProtoDefaults;
pub use freepush_model::{FrictionModel, Model, ObjectParams, ParamError, RobotParams};
pub use mpc::{HessianStrategy, LinearSolver, MpcMode, MpcSettings, MAX_DELAY_PERIODS};
pub use path::{BoxPath, PathFinish, PathStatus, PathTracker};

use freepush_proto::v1 as pb;
use serde::{Deserialize, Serialize};

/// Everything a controller needs: the robot, the box, the MPC settings and
/// the online friction adaptation.
/// This is the configuration `C` of the JSON interface.
///
/// It serialises (the effective configuration); what users write reads
/// only through its partial form, [`parse_partial`] then
/// [`Config::from_proto`], so that there is one schema and one place
/// defaults are filled in and ranges checked. It also deserialises, but
/// only from the complete form [`Serialize`] writes (every field, nothing
/// unknown) and without a check: that is how a checked configuration
/// crosses a process boundary as itself (the server's front to its solver
/// workers, [`to_wire`] and [`from_wire`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub robot: RobotParams,
    pub object: ObjectParams,
    pub mpc: MpcSettings,
    pub adaptation: AdaptationSettings,
}

impl Config {
    pub fn validate(&self) -> Result<(), ParamError> {
        self.robot.validate()?;
        self.object.validate()?;
        self.mpc.validate()?;
        self.adaptation.validate()?;
        if self.mpc.d_margin >= self.object.width / 2.0 {
            return Err(ParamError::new(
                "mpc.d_margin",
                format!(
                    "must be below half the object width ({}), got {}",
                    self.object.width / 2.0,
                    self.mpc.d_margin
                ),
            ));
        }
        if self.mpc.routes && self.mpc.route_speed > self.robot.v_max {
            return Err(ParamError::new(
                "mpc.route_speed",
                format!(
                    "must be at most robot.v_max ({}), got {}",
                    self.robot.v_max, self.mpc.route_speed
                ),
            ));
        }
        if let Some(c) = self.mpc.route_cruise_speed {
            if c > self.robot.v_max {
                return Err(ParamError::new(
                    "mpc.route_cruise_speed",
                    format!(
                        "must be at most robot.v_max ({}), got {c}",
                        self.robot.v_max
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Pose goals with a route: the box speed on its straight parts, m/s
    /// (`mpc.route_cruise_speed`, or `robot.v_max` when unset).
    pub fn route_cruise_speed(&self) -> f64 {
        self.mpc.route_cruise_speed.unwrap_or(self.robot.v_max)
    }

    /// The stage weight on the object's squared distance to the goal of a
    /// pose goal planned with the terminal cost: `mpc.route_terminal_weight`
    /// when pose goals have routes (`mpc.routes`: such plans finish what a
    /// route did not), else `mpc.stage_position_weight` (the paper's
    /// formulation, all of a pose goal's plans). Two settings, because the
    /// two kinds of plan want different weights (0.003 and 0), chosen by
    /// whether routes are on, not a setting of its own.
    pub fn terminal_stage_weight(&self) -> f64 {
        if self.mpc.routes {
            self.mpc.route_terminal_weight
        } else {
            self.mpc.stage_position_weight
        }
    }

    pub fn model(&self) -> Model {
        Model::new(self.robot, self.object)
    }

    /// Bound on |d|, m.
    pub fn d_max(&self) -> f64 {
        self.object.width / 2.0 - self.mpc.d_margin
    }

    /// The lever of the push, m: robot centre to box centre along the
    /// pushing direction (`robot.radius + object.depth / 2`). Paths'
    /// bends are judged over it ([`Config::tightest_pushable_curvature`]).
    pub fn push_lever(&self) -> f64 {
        self.robot.radius + self.object.depth / 2.0
    }

    /// The tightest curvature the robot can carry the box round, 1/m: on
    /// an arc of radius R, with the box's heading along it, the robot sits
    /// the lever L behind the box and meets the face at the contact angle
    /// atan(L / R), which `mpc.phi_max_deg` bounds; so R ≥ L / tan φ_max.
    /// A path that bends tighter over a lever's length is refused.
    pub fn tightest_pushable_curvature(&self) -> f64 {
        self.phi_max().tan() / self.push_lever()
    }

    /// Bound on |φ|, rad.
    pub fn phi_max(&self) -> f64 {
        self.mpc.phi_max()
    }

    /// The checked configuration a (partial) message describes: its set
    /// fields over the defaults. Errors name fields relative to the
    /// message (`mpc.horizon`); callers prefix them.
    pub fn from_proto(
        c: Option<&pb::Config>,
        defaults: &ProtoDefaults,
    ) -> Result<Self, ParamError> {
        convert::config_from_proto(c, defaults)
    }

    /// The complete message: every field set, so that
    /// [`Config::from_proto`] gives back exactly `self`.
    pub fn to_proto(&self) -> pb::Config {
        convert::config_to_proto(self)
    }

    /// Parses a partial JSON configuration and fills in the defaults.
    /// Unknown fields, wrong types and out-of-range values are errors
    /// naming the field (`mpc.horizon: must be in [2, 200], got 1`).
    pub fn from_json(text: &str) -> Result<Self, ParamError> {
        Self::from_proto(Some(&parse_partial(text)?), &ProtoDefaults::default())
    }

    /// The complete configuration as pretty JSON (what `freepush-server
    /// config` and `freepush config` print).
    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("configuration serialises")
    }
}

/// A checked domain value (a [`Config`], [`SessionSettings`], a path) as
/// the bytes that carry it across a process boundary: its complete JSON,
/// every double to the bit (serde_json's `float_roundtrip`).
pub fn to_wire<T: Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec(value).expect("domain values serialise")
}

/// The value [`to_wire`] wrote, as it was: nothing is checked again, so
/// the bytes must come from [`to_wire`] of a checked value. An error is a
/// protocol error (other versions on the two sides), not a user's.
pub fn from_wire<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, serde_json::Error> {
    serde_json::from_slice(bytes)
}

/// Parses the partial form of a JSON configuration: fields absent in the
/// text stay unset.
pub fn parse_partial(text: &str) -> Result<pb::Config, ParamError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let parsed: pb::Config = serde_path_to_error::deserialize(&mut de).map_err(json_error)?;
    de.end()
        .map_err(|e| ParamError::new("", format!("invalid JSON: {e}")))?;
    Ok(parsed)
}

/// A serde error as a field error: `mpc.hessian: unknown value ...`.
pub fn json_error(e: serde_path_to_error::Error<serde_json::Error>) -> ParamError {
    let path = e.path().to_string();
    let field = if path == "." { String::new() } else { path };
    ParamError::new(field, e.into_inner().to_string())
}

/// What a pose goal's *miss* does: the box stalled short of the goal
/// (> 2 cm away, no closer over a second) once its route had ended beside
/// it, typically having passed the goal, which free pushing cannot bring
/// it back to (docs/decisions/miss.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum OnMiss {
    /// A new route from where the box stopped loops round to the goal
    /// (at most twice a goal), while the new routes' length stays within
    /// [`SessionSettings::max_reroute_travel`]; past that, stop.
    #[default]
    Reroute,
    /// Stop where the box is, at the best pose reached, and say so: the
    /// replies carry `goal_reached` false, the distance and the reason.
    Stop,
}

/// Settings of one control session, beside its [`Config`]. Like
/// [`Config`], it deserialises only its complete form, unchecked (users'
/// settings are checked by `convert::SessionSetup`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionSettings {
    /// Object distance to the goal that counts as reached, m. Default 0.05
    /// (the benchmarks' success radius). A route's finish slows a box that
    /// would pass beside the goal by more than this (server `controller`
    /// module). Range [0.001, 10].
    pub goal_tolerance: f64,
    /// Contact is lost when the robot centre is more than this behind (or
    /// into) the pushed face, or beyond its ends, m. Default 0.05. Range
    /// [0.001, 1].
    pub contact_tolerance: f64,
    /// Replies carry the planned trajectories. Default false.
    pub include_plan: bool,
    /// What a pose goal's miss does. Default [`OnMiss::Reroute`].
    pub on_miss: OnMiss,
    /// The length of the new routes one pose goal may be given after
    /// misses, m ([`OnMiss::Reroute`]): a reroute that would take them
    /// beyond it stops instead, and says so. 0 never reroutes. Default
    /// [`MAX_REROUTE_TRAVEL`]. Range [0, 1000].
    pub max_reroute_travel: f64,
}

/// Default of [`SessionSettings::max_reroute_travel`], m: above the
/// longest reroute measured on the bench's pose goals, so that the default
/// keeps every measured recovery (docs/decisions/miss.md).
pub const MAX_REROUTE_TRAVEL: f64 = 10.0;

impl Default for SessionSettings {
    fn default() -> Self {
        Self {
            goal_tolerance: 0.05,
            contact_tolerance: 0.05,
            include_plan: false,
            on_miss: OnMiss::Reroute,
            max_reroute_travel: MAX_REROUTE_TRAVEL,
        }
    }
}

impl SessionSettings {
    pub fn validate(&self) -> Result<(), ParamError> {
        use freepush_model::params::check_range;
        check_range("goal_tolerance", self.goal_tolerance, 0.001, 10.0)?;
        check_range("contact_tolerance", self.contact_tolerance, 0.001, 1.0)?;
        check_range("max_reroute_travel", self.max_reroute_travel, 0.0, 1000.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_parse_from_empty_json() {
        assert_eq!(Config::from_json("{}").unwrap(), Config::default());
        Config::default().validate().unwrap();
        SessionSettings::default().validate().unwrap();
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            (r#"{"mpc": {"horizon": 1}}"#, "mpc.horizon"),
            (r#"{"mpc": {"dt": 1.5}}"#, "mpc.dt"),
            (r#"{"mpc": {"phi_max_deg": 95}}"#, "mpc.phi_max_deg"),
            (r#"{"mpc": {"q": [1, -1, 0]}}"#, "mpc.q[1]"),
            (r#"{"mpc": {"d_margin": 0.4}}"#, "mpc.d_margin"),
            (r#"{"mpc": {"deadline_ms": 1e30}}"#, "mpc.deadline_ms"),
            (r#"{"mpc": {"max_iter": 4294967295}}"#, "mpc.max_iter"),
            (r#"{"mpc": {"hessian": "bfgs"}}"#, "mpc.hessian"),
            (r#"{"mpc": {"mode": "sticky"}}"#, "mpc.mode"),
            (
                r#"{"mpc": {"stable_contact_mu": 2.5}}"#,
                "mpc.stable_contact_mu",
            ),
            (
                r#"{"mpc": {"mode": "stable", "min_push_force": 1}}"#,
                "mpc.min_push_force",
            ),
            (r#"{"mpc": {"horizon": -3}}"#, "mpc.horizon"),
            (r#"{"mpc": {"horizn": 3}}"#, "mpc.horizn"),
            (r#"{"robot": {"radius": 0}}"#, "robot.radius"),
            (r#"{"robot": {"radius": 1e300}}"#, "robot.radius"),
            (r#"{"object": {"mu": -0.1}}"#, "object.mu"),
            (r#"{"object": {"mass": 1e-300}}"#, "object.mass"),
            (r#"{"adaptation": {"window": 0}}"#, "adaptation.window"),
            (r#"{"adaptation": {"enabled": 1}}"#, "adaptation.enabled"),
            (r#"{"adaptation": {"windw": 3}}"#, "adaptation.windw"),
        ];
        for (json, field) in cases {
            let e = Config::from_json(json).unwrap_err();
            assert_eq!(e.field, field, "{json}: {e}");
        }
        let e = Config::from_json(r#"{"mpc": {"horizn": 3}}"#).unwrap_err();
        assert!(e.reason.contains("horizn"), "{e}");
    }

    #[test]
    fn terminal_plans_weigh_the_goal_distance_by_whether_routes_are_on() {
        let c = Config::from_json(
            r#"{"mpc": {"stage_position_weight": 0.5, "route_terminal_weight": 0.02}}"#,
        )
        .unwrap();
        assert_eq!(c.terminal_stage_weight(), 0.02);
        let c = Config::from_json(
            r#"{"mpc": {"stage_position_weight": 0.5, "route_terminal_weight": 0.02, "routes": false}}"#,
        )
        .unwrap();
        assert_eq!(c.terminal_stage_weight(), 0.5);
        let e = Config::from_json(r#"{"mpc": {"route_terminal_weight": -1}}"#).unwrap_err();
        assert_eq!(e.field, "mpc.route_terminal_weight");
    }

    #[test]
    fn checked_values_cross_the_wire_as_themselves() {
        let mut c = Config::default();
        c.mpc.hessian = HessianStrategy::LimitedMemory;
        c.mpc.min_push_force = Some(0.5);
        c.mpc.route_cruise_speed = Some(0.25);
        c.object.inertia = Some(0.07);
        c.adaptation.enabled = true;
        // Doubles whose shortest decimal form a lossy parser gets wrong in
        // the last bit, and every bit pattern of a sweep.
        c.mpc.dt = 0.1 + 0.2;
        c.robot.radius = f64::from_bits(0.27f64.to_bits() + 1);
        let mut bits = 0x3fb9_9999_9999_999a_u64;
        for _ in 0..2000 {
            bits = bits
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let x = f64::from_bits(0x3f00_0000_0000_0000 | (bits >> 12));
            c.object.mu = x;
            let back: Config = from_wire(&to_wire(&c)).unwrap();
            assert_eq!(back.object.mu.to_bits(), x.to_bits(), "{x:e}");
            assert_eq!(back, c);
        }
        let s = SessionSettings {
            goal_tolerance: 0.03,
            on_miss: OnMiss::Stop,
            include_plan: true,
            ..SessionSettings::default()
        };
        assert_eq!(from_wire::<SessionSettings>(&to_wire(&s)).unwrap(), s);
        let p = BoxPath::new(
            BoxPath::along_arcs([0.1, 0.2, 0.3], &[(1.0, 1.5), (-1.0, 1.5)]),
            Some(0.7),
            0.15,
            PathFinish::Hold,
        )
        .unwrap();
        assert_eq!(from_wire::<BoxPath>(&to_wire(&p)).unwrap(), p);
        // Only the complete form reads: a partial one is a protocol error.
        assert!(from_wire::<Config>(br#"{"mpc": {"horizon": 3}}"#).is_err());
    }

    #[test]
    fn printed_configuration_reads_back_as_itself() {
        let mut c = Config::default();
        c.mpc.hessian = HessianStrategy::LimitedMemory;
        c.mpc.min_push_force = Some(0.5);
        c.object.friction_model = FrictionModel::Isotropic;
        c.object.inertia = Some(0.07);
        c.adaptation.enabled = true;
        c.adaptation.max_scale = 1.5;
        assert_eq!(Config::from_json(&c.to_json_pretty()).unwrap(), c);
        let d = Config::default();
        assert_eq!(Config::from_json(&d.to_json_pretty()).unwrap(), d);
    }
}
