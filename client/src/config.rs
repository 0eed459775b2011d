//! Typed builders for the messages that configure the MPC
//! ([`pb::Config`], [`pb::SessionConfig`], [`pb::Goal`]).
//!
//! Every setter has the name of its proto field and sets that field only.
//! A field left unset is left unset in the message, so the server applies
//! its default; the builders never invent values. What each setting means,
//! its default and its range are documented once, on the settings of
//! [`freepush_config`] ([`RobotParams`](freepush_config::RobotParams),
//! [`ObjectParams`](freepush_config::ObjectParams),
//! [`MpcSettings`](freepush_config::MpcSettings),
//! [`AdaptationSettings`](freepush_config::AdaptationSettings),
//! [`SessionSettings`](freepush_config::SessionSettings)), and
//! [`effective`] shows the complete configuration a message means.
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

use freepush_config::{Config, ParamError, ProtoDefaults};
use freepush_proto::v1 as pb;

pub use freepush_config::parse_partial;
pub use pb::{FrictionModel, Hessian, LinearSolver, MpcMode};

/// The complete, checked configuration that `config` means with every
/// unset field at its default (the server's `--default-deadline-ms` aside).
pub fn effective(config: &pb::Config) -> Result<Config, ParamError> {
    Config::from_proto(Some(config), &ProtoDefaults::default())
}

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
        /// Disc radius, m
        radius: f64,
        /// Forward speed limit, m/s
        v_max: f64,
        /// Turn-rate limit, rad/s
        omega_max: f64,
        /// Linear acceleration limit, m/s²
        a_max: f64,
        /// Angular acceleration limit, rad/s²
        xi_max: f64,
    }
}

/// Builds [`pb::ObjectParams`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObjectBuilder(pub pb::ObjectParams);

impl ObjectBuilder {
    setters! {
        /// Extent along the pushing direction, m
        depth: f64,
        /// Length of the pushed face, m
        width: f64,
        /// Mass, kg
        mass: f64,
        /// Yaw inertia, kg m²
        inertia: f64,
        /// Ground friction coefficient
        mu: f64,
        /// Steepness of the friction sigmoid, s/m
        friction_steepness: f64,
        /// Robot-face Coulomb friction μ_c (0: frictionless, the paper's)
        contact_mu: f64,
        /// Steepness of the contact friction's smoothing, s/m
        contact_steepness: f64,
    }

    /// Friction law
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
        /// Number of intervals N
        horizon: u32,
        /// Sampling time, s
        dt: f64,
        /// RK4 steps per interval
        substeps: u32,
        /// Stage weight on the object's squared distance to the goal
        stage_position_weight: f64,
        /// Stage weight on φ², the object's yaw on the robot
        contact_angle_weight: f64,
        /// Bound on |φ|, degrees
        phi_max_deg: f64,
        /// Margin from the face's ends, m
        d_margin: f64,
        /// Path constraint f_n ≥ value, N
        min_push_force: f64,
        /// Wall-clock deadline of one control step, ms
        deadline_ms: f64,
        /// Ipopt iteration limit per solve
        max_iter: u32,
        /// Iterations after which a warm-started solve may stop (0: to convergence)
        warm_iterations: u32,
        /// Iterations after which a solve from rolled-out guesses may stop (0: to convergence)
        cold_iterations: u32,
        /// Largest dynamics violation of a plan a solve may stop at
        truncate_violation: f64,
        /// Ipopt convergence tolerance
        tol: f64,
        /// Weight of the box's squared distance to the path reference
        path_weight: f64,
        /// Weight of the error along the path, as a fraction of `path_weight`
        path_lag_fraction: f64,
        /// Pose goals get a route to the goal (false: the terminal cost alone)
        routes: bool,
        /// Pose goals with a route: box speed along its turns and approach, m/s
        route_speed: f64,
        /// Pose goals with a route: radius of its turn towards the goal, m
        route_radius: f64,
        /// Pose goals with a route: its tracking weight
        route_weight: f64,
        /// Pose goals with a route: length of its finish, m (0: none)
        route_finish_length: f64,
        /// Pose goals with a route: how much heavier its weights are over the finish
        route_finish_factor: f64,
        /// Pose goals with a route: box speed on its straight parts, m/s (unset: `robot.v_max`)
        route_cruise_speed: f64,
        /// Pose goals with a route: length of its approach at `route_speed`, m
        route_approach_length: f64,
        /// Pose goals with a route: the stage weight on the goal distance of the terminal-cost plans that finish where the route does not
        route_terminal_weight: f64,
        /// Stable mode: contact friction bounding the curvature
        stable_contact_mu: f64,
        /// Actuation delay of the robot stack, control periods (planned ahead over)
        delay_periods: u32,
        /// Estimate the actuation delay online, starting from `delay_periods`
        estimate_delay: bool,
    }

    /// Terminal weight diag(Q) on the object pose `[x, y, θ]`
    pub fn q(mut self, q: [f64; 3]) -> Self {
        self.0.q = q.to_vec();
        self
    }

    /// Control weight diag(R) on `[a, ξ]`
    pub fn r(mut self, r: [f64; 2]) -> Self {
        self.0.r = r.to_vec();
        self
    }

    /// Hessian strategy
    pub fn hessian(mut self, hessian: Hessian) -> Self {
        self.0.hessian = hessian as i32;
        self
    }

    /// Linear solver of Ipopt's KKT systems (MUMPS or freepush's own)
    pub fn linear_solver(mut self, linear_solver: LinearSolver) -> Self {
        self.0.linear_solver = linear_solver as i32;
        self
    }

    /// Free pushing or the stable-pushing baseline
    pub fn mode(mut self, mode: MpcMode) -> Self {
        self.0.mode = mode as i32;
        self
    }
}

/// Builds [`pb::AdaptationSettings`] (online friction adaptation).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AdaptationBuilder(pub pb::AdaptationSettings);

impl AdaptationBuilder {
    setters! {
        /// Fit μ_g online and plan with the estimate
        enabled: bool,
        /// Informative control periods kept in the sliding window
        window: u32,
        /// Informative periods needed before the estimate moves
        min_samples: u32,
        /// Periods per model rollout
        segment: u32,
        /// Robot and box speed below which a period is skipped, m/s
        min_speed: f64,
        /// Lower clamp of the estimate, as a fraction of `object.mu`
        min_scale: f64,
        /// Upper clamp of the estimate, as a multiple of `object.mu`
        max_scale: f64,
        /// Standard deviation of the measured contact coordinates, m
        noise_m: f64,
        /// Spread of the prior on μ_g, as a fraction of `object.mu`
        prior_fraction: f64,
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

    pub fn adaptation(mut self, f: impl FnOnce(AdaptationBuilder) -> AdaptationBuilder) -> Self {
        let b = f(AdaptationBuilder(
            self.config.adaptation.take().unwrap_or_default(),
        ));
        self.config.adaptation = Some(b.0);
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

/// A path message through `points` (box positions, world frame) at
/// `speed` m/s (`None`: the server's default), stopping at the end.
pub fn path(points: &[[f64; 2]], speed: Option<f64>) -> pb::Path {
    pb::Path {
        points: points
            .iter()
            .map(|p| pb::Waypoint {
                x: p[0],
                y: p[1],
                theta: None,
            })
            .collect(),
        speed,
        finish: pb::PathFinish::Stop as i32,
    }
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
        self.session.path = None;
        self
    }

    /// A session that pushes the object along `path` instead of to a goal.
    pub fn path(mut self, path: pb::Path) -> Self {
        self.session.path = Some(path);
        self.session.goal = None;
        self
    }

    /// Replies carry the planned trajectories.
    pub fn include_plan(mut self, on: bool) -> Self {
        self.session.include_plan = on;
        self
    }

    /// Object distance to the goal that counts as reached, m
    pub fn goal_tolerance(mut self, m: f64) -> Self {
        self.session.goal_tolerance = Some(m);
        self
    }

    /// What a pose goal's miss does: a new route (the default) or a stop
    /// where the box is.
    pub fn on_miss(mut self, on_miss: pb::OnMiss) -> Self {
        self.session.on_miss = on_miss as i32;
        self
    }

    /// The length of the new routes one goal may be given after misses, m.
    pub fn max_reroute_travel(mut self, m: f64) -> Self {
        self.session.max_reroute_travel = Some(m);
        self
    }

    /// Separation above which the contact counts as lost, m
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn untouched_sections_stay_absent() {
        let c = ConfigBuilder::new().mpc(|m| m.horizon(12)).build();
        assert!(c.robot.is_none() && c.object.is_none() && c.adaptation.is_none());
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
                    .mode(MpcMode::Stable)
                    .linear_solver(LinearSolver::Structured)
                    .stable_contact_mu(0.3)
            })
            .build();
        assert_eq!(c.robot.as_ref().unwrap().radius, Some(0.3));
        assert_eq!(
            c.object.as_ref().unwrap().friction_model,
            FrictionModel::Isotropic as i32
        );
        assert_eq!(c.mpc.as_ref().unwrap().q, vec![1.0, 1.0, 0.5]);
        let e = effective(&c).unwrap();
        assert_eq!(
            (e.robot.radius, e.robot.v_max, e.robot.omega_max),
            (0.3, 0.4, freepush_config::RobotParams::default().omega_max)
        );
        assert_eq!(e.object.mass, 2.0);
        assert_eq!(
            e.object.width,
            freepush_config::ObjectParams::default().width
        );
        assert_eq!(
            e.object.friction_model,
            freepush_config::FrictionModel::Isotropic
        );
        assert_eq!(e.mpc.dt, freepush_config::MpcSettings::default().dt);
        assert_eq!(e.mpc.mode, freepush_config::MpcMode::Stable);
        assert_eq!(
            e.mpc.linear_solver,
            freepush_config::LinearSolver::Structured
        );
        assert_eq!(e.mpc.stable_contact_mu, 0.3);
    }

    #[test]
    fn adaptation_setters_fill_their_fields() {
        let c = ConfigBuilder::new()
            .adaptation(|a| a.enabled(true).window(60).max_scale(1.5))
            .build();
        let a = c.adaptation.unwrap();
        assert_eq!(
            (a.enabled, a.window, a.max_scale, a.min_samples),
            (Some(true), Some(60), Some(1.5), None)
        );
        let e = effective(&c).unwrap().adaptation;
        let d = freepush_config::AdaptationSettings::default();
        assert_eq!(
            e,
            freepush_config::AdaptationSettings {
                enabled: true,
                window: 60,
                max_scale: 1.5,
                ..d
            }
        );
        let json = parse_partial(r#"{"adaptation": {"enabled": true, "noise_m": 0.002}}"#).unwrap();
        assert_eq!(json.adaptation.unwrap().noise_m, Some(0.002));
    }

    #[test]
    fn json_maps_onto_the_proto() {
        let c = parse_partial(
            r#"{"mpc": {"horizon": 20, "hessian": "exact", "q": [1, 2, 0]}, "object": {"mu": 0.3}}"#,
        )
        .unwrap();
        let m = c.mpc.clone().unwrap();
        assert_eq!(m.horizon, Some(20));
        assert_eq!(m.hessian, Hessian::Exact as i32);
        assert_eq!(m.q, vec![1.0, 2.0, 0.0]);
        assert_eq!(c.object.unwrap().mu, Some(0.3));
        assert!(c.robot.is_none());
    }

    #[test]
    fn json_refuses_unknown_fields_and_names() {
        assert_eq!(
            parse_partial(r#"{"mpc": {"horizn": 3}}"#)
                .unwrap_err()
                .field,
            "mpc.horizn"
        );
        assert_eq!(
            parse_partial(r#"{"mpc": {"hessian": "bfgs"}}"#)
                .unwrap_err()
                .field,
            "mpc.hessian"
        );
    }

    #[test]
    fn a_session_says_what_a_miss_does() {
        let s = SessionConfigBuilder::new(1.5, 0.2)
            .on_miss(pb::OnMiss::Stop)
            .max_reroute_travel(3.0)
            .build();
        assert_eq!(s.on_miss, pb::OnMiss::Stop as i32);
        assert_eq!(s.max_reroute_travel, Some(3.0));
        let s = SessionConfigBuilder::new(1.5, 0.2).build();
        assert_eq!(s.on_miss, pb::OnMiss::Unspecified as i32);
        assert_eq!(s.max_reroute_travel, None);
    }
}
