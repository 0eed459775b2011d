//! Typed builders for the messages that configure the MPC
//! ([`pb::Config`], [`pb::SessionConfig`], [`pb::Goal`]), the JSON form of
//! a configuration (the same schema as `freepush-server`'s offline
//! commands), and the resolution of a configuration against the model's
//! defaults for the client's embedded plant.
//!
//! Every setter has the name of its proto field. A field left unset is
//! left unset in the message, so the server applies its documented
//! default; the builders never invent values.
//!
//! ```
//! use freepush_client::config::{ConfigBuilder, SessionConfigBuilder};
//! let config = ConfigBuilder::new()
//!     .mpc(|m| m.horizon(20).deadline_ms(80.0))
//!     .object(|o| o.mass(2.0).mu(0.3))
//!     .build();
//! let session = SessionConfigBuilder::new(1.5, 0.0)
//!     .config(config)
//!     .session_name("robot-1")
//!     .build();
//! assert_eq!(session.config.unwrap().mpc.unwrap().horizon, Some(20));
//! ```

use freepush_model::{Model, ObjectParams, RobotParams};
use freepush_proto::v1 as pb;
use serde::{Deserialize, Serialize};

pub use pb::{FrictionModel, Hessian};

/// Default MPC sampling time of the server, s (used when `mpc.dt` is unset).
pub const DEFAULT_DT: f64 = 0.1;
/// Default goal tolerance of a session, m.
pub const DEFAULT_GOAL_TOLERANCE: f64 = 0.05;

macro_rules! setters {
    ($($(#[$doc:meta])* $name:ident: $ty:ty),* $(,)?) => {
        $(
            $(#[$doc])*
            pub fn $name(mut self, value: $ty) -> Self {
                self.0.$name = Some(value);
                self
            }
        )*
    };
}

/// Builds [`pb::RobotParams`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RobotBuilder(pub pb::RobotParams);

impl RobotBuilder {
    setters! {
        /// Disc radius, m (server default 0.27).
        radius: f64,
        /// Forward speed limit, m/s (default 0.3).
        v_max: f64,
        /// Turn-rate limit, rad/s (default 0.5).
        omega_max: f64,
        /// Linear acceleration limit, m/s² (default 0.5).
        a_max: f64,
        /// Angular acceleration limit, rad/s² (default 1.0).
        xi_max: f64,
    }
}

/// Builds [`pb::ObjectParams`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObjectBuilder(pub pb::ObjectParams);

impl ObjectBuilder {
    setters! {
        /// Extent along the pushing direction, m (default 0.386).
        depth: f64,
        /// Length of the pushed face, m (default 0.585).
        width: f64,
        /// Mass, kg (default 1.5).
        mass: f64,
        /// Yaw inertia, kg m² (default: uniform box).
        inertia: f64,
        /// Ground friction coefficient (default 0.4).
        mu: f64,
        /// Steepness of the friction sigmoid, s/m (default 1).
        friction_steepness: f64,
    }

    /// Friction law (default tanh).
    pub fn friction_model(mut self, model: FrictionModel) -> Self {
        self.0.friction_model = model as i32;
        self
    }
}

/// Builds [`pb::MpcSettings`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MpcBuilder(pub pb::MpcSettings);

impl MpcBuilder {
    setters! {
        /// Number of intervals N (default 30).
        horizon: u32,
        /// Sampling time, s (default 0.1).
        dt: f64,
        /// RK4 steps per interval (default 1).
        substeps: u32,
        /// Stage weight on the object's squared distance to the goal (default 0).
        stage_position_weight: f64,
        /// Bound on |φ|, degrees (default 60).
        phi_max_deg: f64,
        /// Margin from the face's ends, m (default 0.02).
        d_margin: f64,
        /// Path constraint f_n ≥ value, N (default: none).
        min_push_force: f64,
        /// Wall-clock deadline of one control step, ms (default 50).
        deadline_ms: f64,
        /// Ipopt iteration limit per solve (default 100).
        max_iter: u32,
        /// Ipopt convergence tolerance (default 1e-6).
        tol: f64,
    }

    /// Terminal weight diag(Q) on the object pose `[x, y, θ]` (default `[1, 1, 0]`).
    pub fn q(mut self, q: [f64; 3]) -> Self {
        self.0.q = q.to_vec();
        self
    }

    /// Control weight diag(R) on `[a, ξ]` (default `[1e-3, 1e-3]`).
    pub fn r(mut self, r: [f64; 2]) -> Self {
        self.0.r = r.to_vec();
        self
    }

    /// Hessian strategy (default: the server's, limited memory).
    pub fn hessian(mut self, hessian: Hessian) -> Self {
        self.0.hessian = hessian as i32;
        self
    }
}

/// Builds a [`pb::Config`]; sections never touched stay absent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConfigBuilder {
    config: pb::Config,
}

impl ConfigBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts from an existing message (for example one parsed from JSON).
    pub fn from_config(config: pb::Config) -> Self {
        Self { config }
    }

    pub fn robot(mut self, f: impl FnOnce(RobotBuilder) -> RobotBuilder) -> Self {
        let b = f(RobotBuilder(self.config.robot.take().unwrap_or_default()));
        self.config.robot = Some(b.0);
        self
    }

    pub fn object(mut self, f: impl FnOnce(ObjectBuilder) -> ObjectBuilder) -> Self {
        let b = f(ObjectBuilder(self.config.object.take().unwrap_or_default()));
        self.config.object = Some(b.0);
        self
    }

    pub fn mpc(mut self, f: impl FnOnce(MpcBuilder) -> MpcBuilder) -> Self {
        let b = f(MpcBuilder(self.config.mpc.take().unwrap_or_default()));
        self.config.mpc = Some(b.0);
        self
    }

    pub fn build(self) -> pb::Config {
        self.config
    }
}

/// An object goal position (heading 0).
pub fn goal(x: f64, y: f64) -> pb::Goal {
    pb::Goal { x, y, theta: 0.0 }
}

/// Builds the first message of a control stream, [`pb::SessionConfig`].
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfigBuilder {
    session: pb::SessionConfig,
}

impl SessionConfigBuilder {
    /// A session pushing the object to `(x, y)` with the server's default configuration.
    pub fn new(x: f64, y: f64) -> Self {
        Self {
            session: pb::SessionConfig {
                goal: Some(goal(x, y)),
                ..Default::default()
            },
        }
    }

    pub fn config(mut self, config: pb::Config) -> Self {
        self.session.config = Some(config);
        self
    }

    pub fn goal(mut self, goal: pb::Goal) -> Self {
        self.session.goal = Some(goal);
        self
    }

    /// Replies carry the planned trajectories.
    pub fn include_plan(mut self, on: bool) -> Self {
        self.session.include_plan = on;
        self
    }

    /// Object distance to the goal that counts as reached, m (default 0.05).
    pub fn goal_tolerance(mut self, m: f64) -> Self {
        self.session.goal_tolerance = Some(m);
        self
    }

    /// Separation above which the contact counts as lost, m (default 0.05).
    pub fn contact_tolerance(mut self, m: f64) -> Self {
        self.session.contact_tolerance = Some(m);
        self
    }

    /// Free text for the server's logs and stats.
    pub fn session_name(mut self, name: impl Into<String>) -> Self {
        self.session.session_name = name.into();
        self
    }

    pub fn build(self) -> pb::SessionConfig {
        self.session
    }
}

// ---------- JSON form ----------

/// `robot` section of the JSON configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotJson {
    pub radius: Option<f64>,
    pub v_max: Option<f64>,
    pub omega_max: Option<f64>,
    pub a_max: Option<f64>,
    pub xi_max: Option<f64>,
}

/// `object` section of the JSON configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectJson {
    pub depth: Option<f64>,
    pub width: Option<f64>,
    pub mass: Option<f64>,
    pub inertia: Option<f64>,
    pub mu: Option<f64>,
    pub friction_steepness: Option<f64>,
    /// `"tanh"` or `"isotropic"`.
    pub friction_model: Option<String>,
}

/// `mpc` section of the JSON configuration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcJson {
    pub horizon: Option<u32>,
    pub dt: Option<f64>,
    pub substeps: Option<u32>,
    pub q: Option<Vec<f64>>,
    pub r: Option<Vec<f64>>,
    pub stage_position_weight: Option<f64>,
    pub phi_max_deg: Option<f64>,
    pub d_margin: Option<f64>,
    pub min_push_force: Option<f64>,
    pub deadline_ms: Option<f64>,
    pub max_iter: Option<u32>,
    /// `"exact"` or `"limited_memory"`.
    pub hessian: Option<String>,
    pub tol: Option<f64>,
}

/// The JSON configuration `{"robot": …, "object": …, "mpc": …}`, the same
/// schema as `freepush-server`'s offline commands; absent fields are unset.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigJson {
    #[serde(default)]
    pub robot: Option<RobotJson>,
    #[serde(default)]
    pub object: Option<ObjectJson>,
    #[serde(default)]
    pub mpc: Option<MpcJson>,
}

impl ConfigJson {
    /// Parses the JSON text of a configuration.
    pub fn parse(text: &str) -> crate::Result<Self> {
        serde_json::from_str(text).map_err(|e| crate::Error::Input(format!("config: {e}")))
    }

    /// The proto message; unknown enum names are refused, naming the field.
    pub fn to_proto(&self) -> crate::Result<pb::Config> {
        let robot = self.robot.as_ref().map(|r| pb::RobotParams {
            radius: r.radius,
            v_max: r.v_max,
            omega_max: r.omega_max,
            a_max: r.a_max,
            xi_max: r.xi_max,
        });
        let object = match &self.object {
            None => None,
            Some(o) => Some(pb::ObjectParams {
                depth: o.depth,
                width: o.width,
                mass: o.mass,
                inertia: o.inertia,
                mu: o.mu,
                friction_steepness: o.friction_steepness,
                friction_model: match o.friction_model.as_deref() {
                    None => FrictionModel::Unspecified,
                    Some("tanh") => FrictionModel::Tanh,
                    Some("isotropic") => FrictionModel::Isotropic,
                    Some(other) => {
                        return Err(crate::Error::Input(format!(
                            "config.object.friction_model: unknown `{other}` (tanh, isotropic)"
                        )))
                    }
                } as i32,
            }),
        };
        let mpc = match &self.mpc {
            None => None,
            Some(m) => Some(pb::MpcSettings {
                horizon: m.horizon,
                dt: m.dt,
                substeps: m.substeps,
                q: m.q.clone().unwrap_or_default(),
                r: m.r.clone().unwrap_or_default(),
                stage_position_weight: m.stage_position_weight,
                phi_max_deg: m.phi_max_deg,
                d_margin: m.d_margin,
                min_push_force: m.min_push_force,
                deadline_ms: m.deadline_ms,
                max_iter: m.max_iter,
                hessian: match m.hessian.as_deref() {
                    None => Hessian::Unspecified,
                    Some("exact") => Hessian::Exact,
                    Some("limited_memory") => Hessian::LimitedMemory,
                    Some(other) => {
                        return Err(crate::Error::Input(format!(
                            "config.mpc.hessian: unknown `{other}` (exact, limited_memory)"
                        )))
                    }
                } as i32,
                tol: m.tol,
            }),
        };
        Ok(pb::Config { robot, object, mpc })
    }
}

// ---------- resolution against defaults ----------

/// The robot parameters a configuration means: its set fields over the
/// model's defaults.
pub fn robot_params(config: &pb::Config) -> RobotParams {
    let mut p = RobotParams::default();
    if let Some(r) = &config.robot {
        p.radius = r.radius.unwrap_or(p.radius);
        p.v_max = r.v_max.unwrap_or(p.v_max);
        p.omega_max = r.omega_max.unwrap_or(p.omega_max);
        p.a_max = r.a_max.unwrap_or(p.a_max);
        p.xi_max = r.xi_max.unwrap_or(p.xi_max);
    }
    p
}

/// The object parameters a configuration means: its set fields over the
/// model's defaults.
pub fn object_params(config: &pb::Config) -> ObjectParams {
    let mut p = ObjectParams::default();
    if let Some(o) = &config.object {
        p.depth = o.depth.unwrap_or(p.depth);
        p.width = o.width.unwrap_or(p.width);
        p.mass = o.mass.unwrap_or(p.mass);
        p.inertia = o.inertia.or(p.inertia);
        p.mu = o.mu.unwrap_or(p.mu);
        p.friction_steepness = o.friction_steepness.unwrap_or(p.friction_steepness);
        if o.friction_model == FrictionModel::Isotropic as i32 {
            p.friction_model = freepush_model::FrictionModel::Isotropic;
        }
    }
    p
}

/// The model a configuration describes (for the embedded plant).
pub fn model(config: &pb::Config) -> Model {
    Model::new(robot_params(config), object_params(config))
}

/// The sampling time a configuration means, s.
pub fn dt(config: &pb::Config) -> f64 {
    config.mpc.as_ref().and_then(|m| m.dt).unwrap_or(DEFAULT_DT)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn untouched_sections_stay_absent() {
        let c = ConfigBuilder::new().mpc(|m| m.horizon(12)).build();
        assert!(c.robot.is_none() && c.object.is_none());
        let m = c.mpc.unwrap();
        assert_eq!(m.horizon, Some(12));
        assert_eq!(m.dt, None);
        assert!(m.q.is_empty());
    }

    #[test]
    fn setters_fill_their_fields() {
        let c = ConfigBuilder::new()
            .robot(|r| r.radius(0.3).v_max(0.4))
            .object(|o| o.mass(2.0).friction_model(FrictionModel::Isotropic))
            .mpc(|m| {
                m.q([1.0, 1.0, 0.5])
                    .hessian(Hessian::Exact)
                    .deadline_ms(5000.0)
            })
            .build();
        assert_eq!(c.robot.as_ref().unwrap().radius, Some(0.3));
        assert_eq!(
            c.object.as_ref().unwrap().friction_model,
            FrictionModel::Isotropic as i32
        );
        assert_eq!(c.mpc.as_ref().unwrap().q, vec![1.0, 1.0, 0.5]);
        let robot = robot_params(&c);
        assert_eq!(
            (robot.radius, robot.v_max, robot.omega_max),
            (0.3, 0.4, 0.5)
        );
        let object = object_params(&c);
        assert_eq!(object.mass, 2.0);
        assert_eq!(object.width, 0.585);
        assert_eq!(
            object.friction_model,
            freepush_model::FrictionModel::Isotropic
        );
        assert_eq!(dt(&c), DEFAULT_DT);
    }

    #[test]
    fn json_maps_onto_the_proto() {
        let j = ConfigJson::parse(
            r#"{"mpc": {"horizon": 20, "hessian": "exact", "q": [1, 2, 0]}, "object": {"mu": 0.3}}"#,
        )
        .unwrap();
        let c = j.to_proto().unwrap();
        let m = c.mpc.unwrap();
        assert_eq!(m.horizon, Some(20));
        assert_eq!(m.hessian, Hessian::Exact as i32);
        assert_eq!(m.q, vec![1.0, 2.0, 0.0]);
        assert_eq!(c.object.unwrap().mu, Some(0.3));
        assert!(c.robot.is_none());
    }

    #[test]
    fn json_refuses_unknown_fields_and_names() {
        assert!(ConfigJson::parse(r#"{"mpc": {"horizn": 3}}"#).is_err());
        let e = ConfigJson::parse(r#"{"mpc": {"hessian": "bfgs"}}"#)
            .unwrap()
            .to_proto()
            .unwrap_err();
        assert!(e.to_string().contains("config.mpc.hessian"), "{e}");
    }
}
