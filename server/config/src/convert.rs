//! Validation in one place: the API's proto messages → checked domain
//! types. Every numeric field must be finite and in its documented range;
//! each refusal is a [`ParamError`] naming the field by its path in the
//! request (`config.mpc.horizon`, `state.values[3]`), which the server
//! turns into `INVALID_ARGUMENT` with a `BadRequest` detail.

use freepush_model::{Control, FrictionModel, Observation, ParamError, State, NU, NX};
use freepush_proto::v1 as pb;

use crate::path::{BoxPath, PathFinish, DEFAULT_PATH_SPEED};
use crate::{
    AdaptationSettings, Config, HessianStrategy, LinearSolver, MpcMode, MpcSettings, OnMiss,
    SessionSettings,
};

/// Largest magnitude accepted for poses, states, goals and controls. Far
/// beyond anything physical (1000 km, 10⁶ m/s), it keeps the integrator and
/// the solver away from overflow.
pub const MAX_MAGNITUDE: f64 = 1e6;
/// Most controls one Simulate call may roll out.
pub const MAX_SIMULATE_CONTROLS: usize = 10_000;
/// Longest Simulate step, s.
pub const MAX_SIMULATE_DT: f64 = 1.0;
/// Largest speed a Simulate start state may have in any velocity component
/// (`v_r`, `ω_r`, `φ̇`, `ḋ`; m/s or rad/s), and the largest control
/// magnitude (m/s², rad/s²). The adaptive integrator's work grows with the
/// speeds it must resolve: at 10⁶ m/s one control cost ~30 s of CPU. These
/// bounds are still two orders of magnitude past any pushing robot, and
/// with [`MAX_SIMULATE_CONTROLS`] and [`MAX_SIMULATE_DT`] bound the work of
/// one call before it starts.
pub const MAX_SIMULATE_SPEED: f64 = 100.0;
/// Longest simulated time of one Simulate call (controls × dt), s.
pub const MAX_SIMULATE_SECONDS: f64 = 600.0;
pub const MAX_SIMULATE_CONTROL: f64 = 1000.0;
/// Smallest `object.inertia` a Simulate call may give, as a fraction of
/// the uniform box's `mass (depth² + width²) / 12`. The adaptive
/// integrator's work grows as the inertia shrinks (the contact equations
/// become stiff, and for tiny inertias their solution blows up): one 0.1 s
/// control of the paper's box at μ = 5, k = 1000 took 5 ms with the
/// uniform inertia, 24 ms at a tenth of it, 0.24 s at a hundredth, 2.5 s
/// at a thousandth and 11 s at 10⁻⁶ kg m². (A Control session's
/// fixed-step integration costs the same at any inertia.)
pub const MIN_SIMULATE_INERTIA_FRACTION: f64 = 0.1;
/// Computation one Simulate call may take, s of wall time, checked after
/// each control: the bounds above keep ordinary calls far below it (600 s
/// of the default box simulate in about 0.03 s), but the integrator's work
/// depends on the speeds the controls reach and the stiffness of the
/// friction. A call over it is refused with RESOURCE_EXHAUSTED.
pub const MAX_SIMULATE_COMPUTE_S: f64 = 10.0;

fn finite(field: &str, v: f64) -> Result<f64, ParamError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ParamError::new(field, format!("must be finite, got {v}")))
    }
}

/// Finite and at most [`MAX_MAGNITUDE`] in magnitude.
fn bounded(field: &str, v: f64) -> Result<f64, ParamError> {
    finite(field, v)?;
    if v.abs() > MAX_MAGNITUDE {
        return Err(ParamError::new(
            field,
            format!("magnitude must be at most {MAX_MAGNITUDE:e}, got {v}"),
        ));
    }
    Ok(v)
}

fn opt_finite(field: &str, v: Option<f64>) -> Result<Option<f64>, ParamError> {
    v.map(|v| finite(field, v)).transpose()
}

fn required<'a, T>(field: &str, v: &'a Option<T>) -> Result<&'a T, ParamError> {
    v.as_ref()
        .ok_or_else(|| ParamError::new(field, "is required"))
}

/// Defaults that the serving process chooses where a request leaves a
/// field unset (the rest come from the settings' [`Default`]s).
#[derive(Debug, Clone, Copy)]
pub struct ProtoDefaults {
    /// `mpc.deadline_ms` when the request leaves it unset.
    pub deadline_ms: f64,
}

impl Default for ProtoDefaults {
    fn default() -> Self {
        Self {
            deadline_ms: MpcSettings::default().deadline_ms,
        }
    }
}

fn set(slot: &mut f64, field: &str, given: Option<f64>) -> Result<(), ParamError> {
    if let Some(v) = opt_finite(field, given)? {
        *slot = v;
    }
    Ok(())
}

fn weights<const K: usize>(
    slot: &mut [f64; K],
    field: &str,
    given: &[f64],
) -> Result<(), ParamError> {
    if given.is_empty() {
        return Ok(());
    }
    if given.len() != K {
        return Err(ParamError::new(
            field,
            format!("must have {K} elements when given, got {}", given.len()),
        ));
    }
    for (i, v) in given.iter().enumerate() {
        slot[i] = finite(&format!("{field}[{i}]"), *v)?;
    }
    Ok(())
}

/// A configuration that passed every check: the set fields of `c` over
/// the defaults. Field names in errors are relative to the `Config`
/// message (`robot.radius`); callers prefix them.
pub fn config_from_proto(
    c: Option<&pb::Config>,
    defaults: &ProtoDefaults,
) -> Result<Config, ParamError> {
    let mut config = Config::default();
    config.mpc.deadline_ms = defaults.deadline_ms;
    if let Some(r) = c.and_then(|c| c.robot.as_ref()) {
        let robot = &mut config.robot;
        set(&mut robot.radius, "robot.radius", r.radius)?;
        set(&mut robot.v_max, "robot.v_max", r.v_max)?;
        set(&mut robot.omega_max, "robot.omega_max", r.omega_max)?;
        set(&mut robot.a_max, "robot.a_max", r.a_max)?;
        set(&mut robot.xi_max, "robot.xi_max", r.xi_max)?;
    }
    if let Some(o) = c.and_then(|c| c.object.as_ref()) {
        let object = &mut config.object;
        set(&mut object.depth, "object.depth", o.depth)?;
        set(&mut object.width, "object.width", o.width)?;
        set(&mut object.mass, "object.mass", o.mass)?;
        set(&mut object.mu, "object.mu", o.mu)?;
        set(
            &mut object.friction_steepness,
            "object.friction_steepness",
            o.friction_steepness,
        )?;
        set(&mut object.contact_mu, "object.contact_mu", o.contact_mu)?;
        set(
            &mut object.contact_steepness,
            "object.contact_steepness",
            o.contact_steepness,
        )?;
        object.inertia = opt_finite("object.inertia", o.inertia)?;
        object.friction_model = match pb::FrictionModel::try_from(o.friction_model) {
            Ok(pb::FrictionModel::Unspecified) => FrictionModel::default(),
            Ok(pb::FrictionModel::Tanh) => FrictionModel::Tanh,
            Ok(pb::FrictionModel::Isotropic) => FrictionModel::Isotropic,
            Err(_) => return Err(unknown_enum("object.friction_model", o.friction_model)),
        };
    }
    if let Some(m) = c.and_then(|c| c.mpc.as_ref()) {
        let mpc = &mut config.mpc;
        if let Some(h) = m.horizon {
            mpc.horizon = h as usize;
        }
        set(&mut mpc.dt, "mpc.dt", m.dt)?;
        if let Some(s) = m.substeps {
            mpc.substeps = s as usize;
        }
        weights(&mut mpc.q, "mpc.q", &m.q)?;
        weights(&mut mpc.r, "mpc.r", &m.r)?;
        set(
            &mut mpc.stage_position_weight,
            "mpc.stage_position_weight",
            m.stage_position_weight,
        )?;
        set(
            &mut mpc.contact_angle_weight,
            "mpc.contact_angle_weight",
            m.contact_angle_weight,
        )?;
        set(&mut mpc.phi_max_deg, "mpc.phi_max_deg", m.phi_max_deg)?;
        set(&mut mpc.d_margin, "mpc.d_margin", m.d_margin)?;
        set(&mut mpc.deadline_ms, "mpc.deadline_ms", m.deadline_ms)?;
        set(&mut mpc.tol, "mpc.tol", m.tol)?;
        set(&mut mpc.path_weight, "mpc.path_weight", m.path_weight)?;
        set(
            &mut mpc.path_lag_fraction,
            "mpc.path_lag_fraction",
            m.path_lag_fraction,
        )?;
        // `route_speed` 0 turned routes off before `routes` had a name of
        // its own, and still does (the speed stays its default).
        if m.route_speed == Some(0.0) {
            if m.routes == Some(true) {
                return Err(ParamError::new(
                    "mpc.route_speed",
                    "must be > 0 with mpc.routes true (0 turns routes off), got 0",
                ));
            }
            mpc.routes = false;
        } else {
            set(&mut mpc.route_speed, "mpc.route_speed", m.route_speed)?;
        }
        if let Some(routes) = m.routes {
            mpc.routes = routes;
        }
        set(&mut mpc.route_radius, "mpc.route_radius", m.route_radius)?;
        set(&mut mpc.route_weight, "mpc.route_weight", m.route_weight)?;
        set(
            &mut mpc.route_finish_length,
            "mpc.route_finish_length",
            m.route_finish_length,
        )?;
        set(
            &mut mpc.route_finish_factor,
            "mpc.route_finish_factor",
            m.route_finish_factor,
        )?;
        mpc.route_cruise_speed = opt_finite("mpc.route_cruise_speed", m.route_cruise_speed)?;
        set(
            &mut mpc.route_approach_length,
            "mpc.route_approach_length",
            m.route_approach_length,
        )?;
        set(
            &mut mpc.route_terminal_weight,
            "mpc.route_terminal_weight",
            m.route_terminal_weight,
        )?;
        if let Some(k) = m.delay_periods {
            mpc.delay_periods = k as usize;
        }
        if let Some(e) = m.estimate_delay {
            mpc.estimate_delay = e;
        }
        mpc.min_push_force = opt_finite("mpc.min_push_force", m.min_push_force)?;
        if let Some(it) = m.max_iter {
            mpc.max_iter = it;
        }
        if let Some(it) = m.warm_iterations {
            mpc.warm_iterations = it;
        }
        if let Some(it) = m.cold_iterations {
            mpc.cold_iterations = it;
        }
        set(
            &mut mpc.truncate_violation,
            "mpc.truncate_violation",
            m.truncate_violation,
        )?;
        mpc.hessian = match pb::Hessian::try_from(m.hessian) {
            Ok(pb::Hessian::Unspecified) => HessianStrategy::default(),
            Ok(pb::Hessian::Exact) => HessianStrategy::Exact,
            Ok(pb::Hessian::LimitedMemory) => HessianStrategy::LimitedMemory,
            Err(_) => return Err(unknown_enum("mpc.hessian", m.hessian)),
        };
        mpc.linear_solver = match pb::LinearSolver::try_from(m.linear_solver) {
            Ok(pb::LinearSolver::Unspecified) => LinearSolver::default(),
            Ok(pb::LinearSolver::Mumps) => LinearSolver::Mumps,
            Ok(pb::LinearSolver::Structured) => LinearSolver::Structured,
            Err(_) => return Err(unknown_enum("mpc.linear_solver", m.linear_solver)),
        };
        mpc.mode = match pb::MpcMode::try_from(m.mode) {
            Ok(pb::MpcMode::Unspecified) => MpcMode::default(),
            Ok(pb::MpcMode::Free) => MpcMode::Free,
            Ok(pb::MpcMode::Stable) => MpcMode::Stable,
            Err(_) => return Err(unknown_enum("mpc.mode", m.mode)),
        };
        set(
            &mut mpc.stable_contact_mu,
            "mpc.stable_contact_mu",
            m.stable_contact_mu,
        )?;
    }
    if let Some(a) = c.and_then(|c| c.adaptation.as_ref()) {
        config.adaptation = adaptation_from_proto(a)?;
    }
    config.validate()?;
    Ok(config)
}

/// The set fields of `a` over the defaults, checked.
fn adaptation_from_proto(a: &pb::AdaptationSettings) -> Result<AdaptationSettings, ParamError> {
    let mut s = AdaptationSettings::default();
    if let Some(on) = a.enabled {
        s.enabled = on;
    }
    for (slot, given) in [
        (&mut s.window, a.window),
        (&mut s.min_samples, a.min_samples),
        (&mut s.segment, a.segment),
    ] {
        if let Some(n) = given {
            *slot = n as usize;
        }
    }
    set(&mut s.min_speed, "adaptation.min_speed", a.min_speed)?;
    set(&mut s.min_scale, "adaptation.min_scale", a.min_scale)?;
    set(&mut s.max_scale, "adaptation.max_scale", a.max_scale)?;
    set(&mut s.noise_m, "adaptation.noise_m", a.noise_m)?;
    set(
        &mut s.prior_fraction,
        "adaptation.prior_fraction",
        a.prior_fraction,
    )?;
    s.validate()?;
    Ok(s)
}

impl TryFrom<&pb::AdaptationSettings> for AdaptationSettings {
    type Error = ParamError;
    /// Field names in errors are relative to `Config` (`adaptation.window`).
    fn try_from(a: &pb::AdaptationSettings) -> Result<Self, ParamError> {
        adaptation_from_proto(a)
    }
}

fn unknown_enum(field: &str, value: i32) -> ParamError {
    ParamError::new(field, format!("unknown value {value}"))
}

/// The canonical message of a checked configuration: every field set, so
/// that [`config_from_proto`] gives back exactly `c` (doubles travel as
/// their bits). This is how a configuration reaches the solver workers.
pub fn config_to_proto(c: &Config) -> pb::Config {
    let (r, o, m) = (&c.robot, &c.object, &c.mpc);
    pb::Config {
        robot: Some(pb::RobotParams {
            radius: Some(r.radius),
            v_max: Some(r.v_max),
            omega_max: Some(r.omega_max),
            a_max: Some(r.a_max),
            xi_max: Some(r.xi_max),
        }),
        object: Some(pb::ObjectParams {
            depth: Some(o.depth),
            width: Some(o.width),
            mass: Some(o.mass),
            inertia: o.inertia,
            mu: Some(o.mu),
            friction_steepness: Some(o.friction_steepness),
            friction_model: match o.friction_model {
                FrictionModel::Tanh => pb::FrictionModel::Tanh,
                FrictionModel::Isotropic => pb::FrictionModel::Isotropic,
            } as i32,
            contact_mu: Some(o.contact_mu),
            contact_steepness: Some(o.contact_steepness),
        }),
        mpc: Some(pb::MpcSettings {
            horizon: Some(m.horizon as u32),
            dt: Some(m.dt),
            substeps: Some(m.substeps as u32),
            q: m.q.to_vec(),
            r: m.r.to_vec(),
            stage_position_weight: Some(m.stage_position_weight),
            contact_angle_weight: Some(m.contact_angle_weight),
            phi_max_deg: Some(m.phi_max_deg),
            d_margin: Some(m.d_margin),
            min_push_force: m.min_push_force,
            deadline_ms: Some(m.deadline_ms),
            max_iter: Some(m.max_iter),
            warm_iterations: Some(m.warm_iterations),
            cold_iterations: Some(m.cold_iterations),
            truncate_violation: Some(m.truncate_violation),
            hessian: match m.hessian {
                HessianStrategy::Exact => pb::Hessian::Exact,
                HessianStrategy::LimitedMemory => pb::Hessian::LimitedMemory,
            } as i32,
            linear_solver: match m.linear_solver {
                LinearSolver::Mumps => pb::LinearSolver::Mumps,
                LinearSolver::Structured => pb::LinearSolver::Structured,
            } as i32,
            tol: Some(m.tol),
            path_weight: Some(m.path_weight),
            path_lag_fraction: Some(m.path_lag_fraction),
            routes: Some(m.routes),
            route_speed: Some(m.route_speed),
            route_radius: Some(m.route_radius),
            route_weight: Some(m.route_weight),
            route_finish_length: Some(m.route_finish_length),
            route_finish_factor: Some(m.route_finish_factor),
            route_cruise_speed: m.route_cruise_speed,
            route_approach_length: Some(m.route_approach_length),
            route_terminal_weight: Some(m.route_terminal_weight),
            mode: match m.mode {
                MpcMode::Free => pb::MpcMode::Free,
                MpcMode::Stable => pb::MpcMode::Stable,
            } as i32,
            stable_contact_mu: Some(m.stable_contact_mu),
            delay_periods: Some(m.delay_periods as u32),
            estimate_delay: Some(m.estimate_delay),
        }),
        adaptation: Some(adaptation_to_proto(&c.adaptation)),
    }
}

/// The complete message of checked adaptation settings.
pub fn adaptation_to_proto(a: &AdaptationSettings) -> pb::AdaptationSettings {
    pb::AdaptationSettings {
        enabled: Some(a.enabled),
        window: Some(a.window as u32),
        min_samples: Some(a.min_samples as u32),
        segment: Some(a.segment as u32),
        min_speed: Some(a.min_speed),
        min_scale: Some(a.min_scale),
        max_scale: Some(a.max_scale),
        noise_m: Some(a.noise_m),
        prior_fraction: Some(a.prior_fraction),
    }
}

/// An object goal `[x, y, θ]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Goal(pub [f64; 3]);

impl TryFrom<&pb::Goal> for Goal {
    type Error = ParamError;
    fn try_from(g: &pb::Goal) -> Result<Self, ParamError> {
        Ok(Goal([
            bounded("x", g.x)?,
            bounded("y", g.y)?,
            bounded("theta", g.theta)?,
        ]))
    }
}

fn goal_field(field: &str, g: &Option<pb::Goal>) -> Result<Goal, ParamError> {
    Goal::try_from(required(field, g)?).map_err(|e| e.under(field))
}

/// A full model state (9 values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckedState(pub State);

impl TryFrom<&pb::State> for CheckedState {
    type Error = ParamError;
    fn try_from(s: &pb::State) -> Result<Self, ParamError> {
        if s.values.len() != NX {
            return Err(ParamError::new(
                "values",
                format!("must have exactly {NX} values, got {}", s.values.len()),
            ));
        }
        let mut x = [0.0; NX];
        for (i, v) in s.values.iter().enumerate() {
            x[i] = bounded(&format!("values[{i}]"), *v)?;
        }
        Ok(CheckedState(x))
    }
}

fn state_field(field: &str, s: &Option<pb::State>) -> Result<State, ParamError> {
    match s {
        // An absent state is an empty one: "must have exactly 9 values, got 0".
        None => CheckedState::try_from(&pb::State::default()),
        Some(s) => CheckedState::try_from(s),
    }
    .map(|s| s.0)
    .map_err(|e| e.under(field))
}

/// A control `[a, ξ]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckedControl(pub Control);

impl TryFrom<&pb::ControlInput> for CheckedControl {
    type Error = ParamError;
    fn try_from(u: &pb::ControlInput) -> Result<Self, ParamError> {
        let c: Control = [bounded("a", u.a)?, bounded("xi", u.xi)?];
        debug_assert_eq!(c.len(), NU);
        Ok(CheckedControl(c))
    }
}

fn pose(field: &str, p: &Option<pb::Pose2D>) -> Result<[f64; 3], ParamError> {
    let p = required(field, p)?;
    Ok([
        bounded(&format!("{field}.x"), p.x)?,
        bounded(&format!("{field}.y"), p.y)?,
        bounded(&format!("{field}.theta"), p.theta)?,
    ])
}

/// A checked path for `config`'s robot. Field names are relative to the
/// `Path` message (`points[2].x`, `speed`).
pub fn path_from_proto(p: &pb::Path, config: &Config) -> Result<BoxPath, ParamError> {
    let n = p.points.len();
    if n > crate::path::MAX_PATH_POINTS {
        // Refused before any per-point work.
        return Err(ParamError::new(
            "points",
            format!(
                "must have between 2 and {} waypoints, got {n}",
                crate::path::MAX_PATH_POINTS
            ),
        ));
    }
    let mut points = Vec::with_capacity(n);
    for (i, w) in p.points.iter().enumerate() {
        points.push([
            bounded(&format!("points[{i}].x"), w.x)?,
            bounded(&format!("points[{i}].y"), w.y)?,
        ]);
        if let Some(t) = w.theta {
            bounded(&format!("points[{i}].theta"), t)?;
        }
    }
    let speed = finite("speed", p.speed.unwrap_or(DEFAULT_PATH_SPEED))?;
    let v_max = config.robot.v_max;
    if !(speed > 0.0 && speed <= v_max) {
        return Err(ParamError::new(
            "speed",
            format!("must be in (0, robot.v_max = {v_max}], got {speed}"),
        ));
    }
    let finish = match pb::PathFinish::try_from(p.finish) {
        Ok(pb::PathFinish::Unspecified | pb::PathFinish::Stop) => PathFinish::Stop,
        Ok(pb::PathFinish::Hold) => PathFinish::Hold,
        Err(_) => return Err(unknown_enum("finish", p.finish)),
    };
    let end_theta = p.points.last().and_then(|w| w.theta);
    let path = BoxPath::new(points, end_theta, speed, finish)?;
    // A bend the robot cannot carry the box round at all is refused; one
    // it could only turn at less than this speed is slowed there by the
    // controller (docs/decisions/paths.md).
    let lever = config.push_lever();
    let bend = path.tightest_bend(lever);
    let limit = config.tightest_pushable_curvature();
    if bend.curvature > limit {
        return Err(ParamError::new(
            "points",
            format!(
                "the path bends to a radius of {:.3} m at {:.2} m along it (judged over \
                 {lever:.3} m, the push's lever): tighter than the {:.3} m the robot can push \
                 the box round (lever / tan(mpc.phi_max_deg)); smooth the bend",
                1.0 / bend.curvature,
                bend.at,
                1.0 / limit
            ),
        ));
    }
    Ok(path)
}

/// The canonical message of a checked path (what a client sends for it).
pub fn path_to_proto(p: &BoxPath) -> pb::Path {
    let n = p.points().len();
    pb::Path {
        points: p
            .points()
            .iter()
            .enumerate()
            .map(|(i, q)| pb::Waypoint {
                x: q[0],
                y: q[1],
                theta: if i + 1 == n { p.end_theta() } else { None },
            })
            .collect(),
        speed: Some(p.speed()),
        finish: match p.finish() {
            PathFinish::Stop => pb::PathFinish::Stop,
            PathFinish::Hold => pb::PathFinish::Hold,
        } as i32,
    }
}

/// Checks a mid-session path for the session's `config` (fields named
/// `path.…`).
pub fn path(p: &pb::Path, config: &Config) -> Result<BoxPath, ParamError> {
    path_from_proto(p, config).map_err(|e| e.under("path"))
}

/// A `SessionConfig.on_miss` value (a `pb::OnMiss`), checked; unspecified
/// is the default.
pub fn on_miss(value: i32) -> Result<OnMiss, ParamError> {
    match pb::OnMiss::try_from(value) {
        Ok(pb::OnMiss::Unspecified) => Ok(OnMiss::default()),
        Ok(pb::OnMiss::Reroute) => Ok(OnMiss::Reroute),
        Ok(pb::OnMiss::Stop) => Ok(OnMiss::Stop),
        Err(_) => Err(unknown_enum("on_miss", value)),
    }
}

/// The opening message of a Control stream, checked.
#[derive(Debug, Clone)]
pub struct SessionSetup {
    pub config: Config,
    /// The pose goal; with a path, its last waypoint.
    pub goal: Goal,
    /// The path to follow to the goal, when one was given.
    pub path: Option<std::sync::Arc<BoxPath>>,
    pub settings: SessionSettings,
    pub name: String,
}

/// Longest session name kept (longer ones are cut).
pub const MAX_NAME_CHARS: usize = 200;

impl SessionSetup {
    /// Field names are relative to `SessionConfig` (`config.mpc.horizon`).
    pub fn from_proto(s: &pb::SessionConfig, defaults: &ProtoDefaults) -> Result<Self, ParamError> {
        let config =
            config_from_proto(s.config.as_ref(), defaults).map_err(|e| e.under("config"))?;
        let (goal, path) = match (&s.goal, &s.path) {
            (Some(_), Some(_)) => {
                return Err(ParamError::new(
                    "path",
                    "give either goal or path, not both",
                ))
            }
            (None, Some(p)) => {
                let p = path(p, &config)?;
                (Goal(p.end_goal()), Some(std::sync::Arc::new(p)))
            }
            (g, None) => (goal_field("goal", g)?, None),
        };
        let mut settings = SessionSettings {
            include_plan: s.include_plan,
            ..SessionSettings::default()
        };
        set(
            &mut settings.goal_tolerance,
            "goal_tolerance",
            s.goal_tolerance,
        )?;
        set(
            &mut settings.contact_tolerance,
            "contact_tolerance",
            s.contact_tolerance,
        )?;
        settings.on_miss = on_miss(s.on_miss)?;
        set(
            &mut settings.max_reroute_travel,
            "max_reroute_travel",
            s.max_reroute_travel,
        )?;
        settings.validate()?;
        Ok(Self {
            config,
            goal,
            path,
            settings,
            name: s.session_name.chars().take(MAX_NAME_CHARS).collect(),
        })
    }
}

/// A checked observation and its sequence number.
#[derive(Debug, Clone, Copy)]
pub struct CheckedObservation {
    pub seq: u64,
    pub observation: Observation,
}

impl TryFrom<&pb::Observation> for CheckedObservation {
    type Error = ParamError;
    fn try_from(o: &pb::Observation) -> Result<Self, ParamError> {
        let object_twist = match &o.object_twist {
            None => None,
            Some(t) => Some([
                bounded("object_twist.vx", t.vx)?,
                bounded("object_twist.vy", t.vy)?,
                bounded("object_twist.omega", t.omega)?,
            ]),
        };
        Ok(CheckedObservation {
            seq: o.seq,
            observation: Observation {
                time: finite("client_time", o.client_time)?,
                robot: pose("robot", &o.robot)?,
                v: bounded("v", o.v)?,
                omega: bounded("omega", o.omega)?,
                object: pose("object", &o.object)?,
                object_twist,
            },
        })
    }
}

/// The message of an observation (what a client sends), numbered `seq`.
pub fn observation_msg(seq: u64, o: &Observation) -> pb::Observation {
    let pose = |p: &[f64; 3]| pb::Pose2D {
        x: p[0],
        y: p[1],
        theta: p[2],
    };
    pb::Observation {
        client_time: o.time,
        seq,
        robot: Some(pose(&o.robot)),
        v: o.v,
        omega: o.omega,
        object: Some(pose(&o.object)),
        object_twist: o.object_twist.map(|t| pb::Twist2D {
            vx: t[0],
            vy: t[1],
            omega: t[2],
        }),
    }
}

/// Checks an observation of a Control stream (fields named `observation.…`).
pub fn observation(o: &pb::Observation) -> Result<CheckedObservation, ParamError> {
    CheckedObservation::try_from(o).map_err(|e| e.under("observation"))
}

/// Checks a mid-session goal (fields named `goal.…`).
pub fn goal(g: &pb::Goal) -> Result<Goal, ParamError> {
    Goal::try_from(g).map_err(|e| e.under("goal"))
}

/// A checked Plan request.
#[derive(Debug, Clone)]
pub struct PlanInput {
    pub config: Config,
    pub state: State,
    pub goal: Goal,
}

impl PlanInput {
    pub fn from_proto(r: &pb::PlanRequest, defaults: &ProtoDefaults) -> Result<Self, ParamError> {
        Ok(Self {
            config: config_from_proto(r.config.as_ref(), defaults)
                .map_err(|e| e.under("config"))?,
            state: state_field("state", &r.state)?,
            goal: goal_field("goal", &r.goal)?,
        })
    }
}

/// A checked Simulate request.
#[derive(Debug, Clone)]
pub struct SimulateInput {
    pub config: Config,
    pub x0: State,
    pub controls: Vec<Control>,
    pub dt: f64,
}

impl SimulateInput {
    pub fn from_proto(
        r: &pb::SimulateRequest,
        defaults: &ProtoDefaults,
    ) -> Result<Self, ParamError> {
        let config =
            config_from_proto(r.config.as_ref(), defaults).map_err(|e| e.under("config"))?;
        if let Some(inertia) = config.object.inertia {
            let o = &config.object;
            let least =
                MIN_SIMULATE_INERTIA_FRACTION * o.mass * (o.depth * o.depth + o.width * o.width)
                    / 12.0;
            if inertia < least {
                return Err(ParamError::new(
                    "config.object.inertia",
                    format!(
                        "Simulate needs at least {MIN_SIMULATE_INERTIA_FRACTION} of the uniform box's \
                         inertia, {least:e} kg m² here (the integration's work grows as the inertia \
                         shrinks), got {inertia}"
                    ),
                ));
            }
        }
        let x0 = state_field("x0", &r.x0)?;
        if r.controls.len() > MAX_SIMULATE_CONTROLS {
            return Err(ParamError::new(
                "controls",
                format!(
                    "at most {MAX_SIMULATE_CONTROLS} controls per call, got {}",
                    r.controls.len()
                ),
            ));
        }
        let controls = r
            .controls
            .iter()
            .enumerate()
            .map(|(k, u)| {
                CheckedControl::try_from(u)
                    .map(|c| c.0)
                    .map_err(|e| e.under(&format!("controls[{k}]")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        for i in [3, 4, 7, 8] {
            if x0[i].abs() > MAX_SIMULATE_SPEED {
                return Err(ParamError::new(
                    format!("x0.values[{i}]"),
                    format!(
                        "a speed, magnitude at most {MAX_SIMULATE_SPEED}, got {}",
                        x0[i]
                    ),
                ));
            }
        }
        for (k, u) in controls.iter().enumerate() {
            for (name, v) in ["a", "xi"].iter().zip(u) {
                if v.abs() > MAX_SIMULATE_CONTROL {
                    return Err(ParamError::new(
                        format!("controls[{k}].{name}"),
                        format!("magnitude at most {MAX_SIMULATE_CONTROL}, got {v}"),
                    ));
                }
            }
        }
        let dt = finite("dt", r.dt)?;
        if !(dt > 0.0 && dt <= MAX_SIMULATE_DT) {
            return Err(ParamError::new(
                "dt",
                format!("must be in (0, {MAX_SIMULATE_DT}], got {dt}"),
            ));
        }
        let span = dt * controls.len() as f64;
        if span > MAX_SIMULATE_SECONDS {
            return Err(ParamError::new(
                "controls",
                format!(
                    "at most {MAX_SIMULATE_SECONDS} s simulated per call, got {} controls of {dt} s",
                    controls.len()
                ),
            ));
        }
        Ok(Self {
            config,
            x0,
            controls,
            dt,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(config: pb::Config) -> pb::SessionConfig {
        pb::SessionConfig {
            config: Some(config),
            goal: Some(pb::Goal {
                x: 1.0,
                y: 0.0,
                theta: 0.0,
            }),
            ..Default::default()
        }
    }

    fn mpc(m: pb::MpcSettings) -> pb::Config {
        pb::Config {
            mpc: Some(m),
            ..Default::default()
        }
    }

    fn robot(r: pb::RobotParams) -> pb::Config {
        pb::Config {
            robot: Some(r),
            ..Default::default()
        }
    }

    fn object(o: pb::ObjectParams) -> pb::Config {
        pb::Config {
            object: Some(o),
            ..Default::default()
        }
    }

    fn err_field(s: &pb::SessionConfig) -> String {
        SessionSetup::from_proto(s, &ProtoDefaults::default())
            .expect_err("must be refused")
            .field
    }

    #[test]
    fn route_speed_zero_still_turns_routes_off() {
        let read = |m: pb::MpcSettings| {
            config_from_proto(
                Some(&pb::Config {
                    mpc: Some(m),
                    ..Default::default()
                }),
                &ProtoDefaults::default(),
            )
        };
        let default = MpcSettings::default();
        assert!(default.routes);
        let old = read(pb::MpcSettings {
            route_speed: Some(0.0),
            ..Default::default()
        })
        .unwrap();
        assert!(!old.mpc.routes);
        assert_eq!(old.mpc.route_speed, default.route_speed);
        // Its complete message says so by name, and reads back as itself.
        let back = config_to_proto(&old);
        assert_eq!(back.mpc.as_ref().unwrap().routes, Some(false));
        assert_eq!(read(back.mpc.unwrap()).unwrap(), old);
        let off = read(pb::MpcSettings {
            routes: Some(false),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(off, old);
        let e = read(pb::MpcSettings {
            routes: Some(true),
            route_speed: Some(0.0),
            ..Default::default()
        })
        .unwrap_err();
        assert_eq!(e.field, "mpc.route_speed");
        for bad in [-0.1, 0.35] {
            let e = read(pb::MpcSettings {
                route_speed: Some(bad),
                ..Default::default()
            })
            .unwrap_err();
            assert_eq!(e.field, "mpc.route_speed", "{bad}");
        }
        // Without routes the route's speed is not held to robot.v_max.
        let slow = read(pb::MpcSettings {
            routes: Some(false),
            route_speed: Some(0.35),
            ..Default::default()
        });
        assert!(slow.is_ok(), "{slow:?}");
    }

    #[test]
    fn empty_session_config_needs_only_a_goal() {
        let s =
            SessionSetup::from_proto(&session(pb::Config::default()), &ProtoDefaults::default())
                .unwrap();
        assert_eq!(s.config, Config::default());
        assert_eq!(s.goal, Goal([1.0, 0.0, 0.0]));
        assert_eq!(s.settings, SessionSettings::default());
        let no_goal = pb::SessionConfig::default();
        assert_eq!(err_field(&no_goal), "goal");
    }

    #[test]
    fn a_session_says_what_a_miss_does() {
        let s = SessionSetup::from_proto(
            &pb::SessionConfig {
                on_miss: pb::OnMiss::Stop as i32,
                max_reroute_travel: Some(0.0),
                ..session(pb::Config::default())
            },
            &ProtoDefaults::default(),
        )
        .unwrap();
        assert_eq!(s.settings.on_miss, OnMiss::Stop);
        assert_eq!(s.settings.max_reroute_travel, 0.0);
        let s = SessionSetup::from_proto(
            &pb::SessionConfig {
                on_miss: pb::OnMiss::Reroute as i32,
                ..session(pb::Config::default())
            },
            &ProtoDefaults::default(),
        )
        .unwrap();
        assert_eq!(s.settings.on_miss, OnMiss::Reroute);
        assert_eq!(
            s.settings.max_reroute_travel,
            crate::MAX_REROUTE_TRAVEL,
            "unset: the default"
        );
    }

    #[test]
    fn server_default_deadline_applies_only_when_unset() {
        let d = ProtoDefaults { deadline_ms: 20.0 };
        let s = SessionSetup::from_proto(&session(pb::Config::default()), &d).unwrap();
        assert_eq!(s.config.mpc.deadline_ms, 20.0);
        let given = session(mpc(pb::MpcSettings {
            deadline_ms: Some(35.0),
            ..Default::default()
        }));
        let s = SessionSetup::from_proto(&given, &d).unwrap();
        assert_eq!(s.config.mpc.deadline_ms, 35.0);
    }

    #[test]
    fn every_field_is_mapped() {
        let c = pb::Config {
            robot: Some(pb::RobotParams {
                radius: Some(0.3),
                v_max: Some(0.4),
                omega_max: Some(0.6),
                a_max: Some(0.7),
                xi_max: Some(1.1),
            }),
            object: Some(pb::ObjectParams {
                depth: Some(0.4),
                width: Some(0.6),
                mass: Some(2.0),
                inertia: Some(0.1),
                mu: Some(0.3),
                friction_steepness: Some(2.0),
                friction_model: pb::FrictionModel::Isotropic as i32,
                contact_mu: Some(0.15),
                contact_steepness: Some(30.0),
            }),
            mpc: Some(pb::MpcSettings {
                horizon: Some(20),
                dt: Some(0.05),
                substeps: Some(2),
                q: vec![2.0, 3.0, 0.5],
                r: vec![0.1, 0.2],
                stage_position_weight: Some(0.5),
                contact_angle_weight: Some(0.02),
                phi_max_deg: Some(45.0),
                d_margin: Some(0.03),
                min_push_force: Some(0.1),
                deadline_ms: Some(40.0),
                max_iter: Some(50),
                warm_iterations: Some(2),
                cold_iterations: Some(7),
                truncate_violation: Some(0.01),
                hessian: pb::Hessian::Exact as i32,
                linear_solver: pb::LinearSolver::Structured as i32,
                tol: Some(1e-5),
                path_weight: Some(2.5),
                path_lag_fraction: Some(0.25),
                routes: Some(false),
                route_speed: Some(0.3),
                route_radius: Some(0.8),
                route_weight: Some(0.7),
                route_finish_length: Some(0.5),
                route_finish_factor: Some(2.0),
                route_cruise_speed: Some(0.25),
                route_approach_length: Some(0.7),
                route_terminal_weight: Some(0.02),
                // Stable mode refuses min_push_force: its mapping has its own test.
                mode: pb::MpcMode::Free as i32,
                stable_contact_mu: Some(0.4),
                delay_periods: Some(2),
                estimate_delay: Some(false),
            }),
            adaptation: Some(pb::AdaptationSettings {
                enabled: Some(true),
                window: Some(30),
                min_samples: Some(12),
                segment: Some(3),
                min_speed: Some(0.05),
                min_scale: Some(0.7),
                max_scale: Some(1.5),
                noise_m: Some(0.01),
                prior_fraction: Some(0.5),
            }),
        };
        let got = config_from_proto(Some(&c), &ProtoDefaults::default()).unwrap();
        assert_eq!(
            got.adaptation,
            AdaptationSettings {
                enabled: true,
                window: 30,
                min_samples: 12,
                segment: 3,
                min_speed: 0.05,
                min_scale: 0.7,
                max_scale: 1.5,
                noise_m: 0.01,
                prior_fraction: 0.5,
            }
        );
        assert_eq!(
            config_to_proto(&got).adaptation,
            c.adaptation,
            "and back to the same message"
        );
        let r = got.robot;
        assert_eq!(
            [r.radius, r.v_max, r.omega_max, r.a_max, r.xi_max],
            [0.3, 0.4, 0.6, 0.7, 1.1]
        );
        let o = got.object;
        assert_eq!(
            [o.depth, o.width, o.mass, o.mu, o.friction_steepness],
            [0.4, 0.6, 2.0, 0.3, 2.0]
        );
        assert_eq!((o.contact_mu, o.contact_steepness), (0.15, 30.0));
        assert_eq!(o.inertia, Some(0.1));
        assert_eq!(o.friction_model, FrictionModel::Isotropic);
        let m = got.mpc;
        assert_eq!((m.horizon, m.dt, m.substeps), (20, 0.05, 2));
        assert_eq!(m.q, [2.0, 3.0, 0.5]);
        assert_eq!(m.r, [0.1, 0.2]);
        assert_eq!(
            [
                m.stage_position_weight,
                m.contact_angle_weight,
                m.phi_max_deg,
                m.d_margin,
                m.deadline_ms,
                m.tol
            ],
            [0.5, 0.02, 45.0, 0.03, 40.0, 1e-5]
        );
        assert_eq!(m.min_push_force, Some(0.1));
        assert_eq!(m.max_iter, 50);
        assert_eq!(
            (m.warm_iterations, m.cold_iterations, m.truncate_violation),
            (2, 7, 0.01)
        );
        assert_eq!(m.hessian, HessianStrategy::Exact);
        assert_eq!(m.linear_solver, LinearSolver::Structured);
        assert_eq!(m.path_weight, 2.5);
        assert_eq!(m.path_lag_fraction, 0.25);
        assert_eq!(
            (m.routes, m.route_speed, m.route_radius, m.route_weight),
            (false, 0.3, 0.8, 0.7)
        );
        assert_eq!((m.route_finish_length, m.route_finish_factor), (0.5, 2.0));
        assert_eq!(
            (m.route_cruise_speed, m.route_approach_length),
            (Some(0.25), 0.7)
        );
        assert_eq!(m.route_terminal_weight, 0.02);
        assert_eq!(m.mode, MpcMode::Free);
        assert_eq!(m.stable_contact_mu, 0.4);
        assert_eq!((m.delay_periods, m.estimate_delay), (2, false));
    }

    #[test]
    fn adaptation_fields_default_when_unset_and_are_checked() {
        let partial = pb::AdaptationSettings {
            enabled: Some(true),
            ..Default::default()
        };
        let got = AdaptationSettings::try_from(&partial).unwrap();
        assert_eq!(
            got,
            AdaptationSettings {
                enabled: true,
                ..AdaptationSettings::default()
            }
        );
        for (bad, field) in [
            (
                pb::AdaptationSettings {
                    window: Some(1),
                    ..Default::default()
                },
                "adaptation.window",
            ),
            (
                pb::AdaptationSettings {
                    window: Some(10),
                    min_samples: Some(11),
                    ..Default::default()
                },
                "adaptation.min_samples",
            ),
            (
                pb::AdaptationSettings {
                    max_scale: Some(f64::INFINITY),
                    ..Default::default()
                },
                "adaptation.max_scale",
            ),
        ] {
            let c = pb::Config {
                adaptation: Some(bad),
                ..Default::default()
            };
            assert_eq!(err_field(&session(c)), format!("config.{field}"));
        }
    }

    #[test]
    fn linear_solver_maps_both_ways_and_unspecified_is_the_default() {
        for (raw, solver) in [
            (pb::LinearSolver::Unspecified, LinearSolver::default()),
            (pb::LinearSolver::Mumps, LinearSolver::Mumps),
            (pb::LinearSolver::Structured, LinearSolver::Structured),
        ] {
            let c = mpc(pb::MpcSettings {
                linear_solver: raw as i32,
                ..Default::default()
            });
            let got = config_from_proto(Some(&c), &ProtoDefaults::default()).unwrap();
            assert_eq!(got.mpc.linear_solver, solver);
            let back = config_to_proto(&got).mpc.unwrap().linear_solver;
            let canonical = match solver {
                LinearSolver::Mumps => pb::LinearSolver::Mumps,
                LinearSolver::Structured => pb::LinearSolver::Structured,
            };
            assert_eq!(back, canonical as i32);
        }
        let bad = mpc(pb::MpcSettings {
            linear_solver: 7,
            ..Default::default()
        });
        assert_eq!(err_field(&session(bad)), "config.mpc.linear_solver");
    }

    #[test]
    fn mode_maps_both_ways_and_unspecified_is_free() {
        for (raw, mode) in [
            (pb::MpcMode::Unspecified, MpcMode::Free),
            (pb::MpcMode::Free, MpcMode::Free),
            (pb::MpcMode::Stable, MpcMode::Stable),
        ] {
            let c = mpc(pb::MpcSettings {
                mode: raw as i32,
                ..Default::default()
            });
            let got = config_from_proto(Some(&c), &ProtoDefaults::default()).unwrap();
            assert_eq!(got.mpc.mode, mode);
            let back = config_to_proto(&got).mpc.unwrap().mode;
            let canonical = match mode {
                MpcMode::Free => pb::MpcMode::Free,
                MpcMode::Stable => pb::MpcMode::Stable,
            };
            assert_eq!(back, canonical as i32);
        }
    }

    #[test]
    fn canonical_messages_round_trip_exactly() {
        let mut odd = Config::default();
        odd.object.mu = 0.1 + 0.2;
        odd.object.inertia = Some(std::f64::consts::PI / 97.0);
        odd.mpc.min_push_force = Some(1.0 / 3.0);
        odd.mpc.hessian = HessianStrategy::Exact;
        odd.object.friction_model = FrictionModel::Isotropic;
        odd.mpc.deadline_ms = 12.345678901234567;
        odd.mpc.stable_contact_mu = 0.7 / 3.0;
        let mut stable = Config::default();
        stable.mpc.mode = MpcMode::Stable;
        for c in [Config::default(), odd, stable] {
            let other = ProtoDefaults { deadline_ms: 99.0 };
            assert_eq!(
                config_from_proto(Some(&config_to_proto(&c)), &other).unwrap(),
                c
            );
        }
    }

    #[test]
    fn bad_session_configs_name_their_field() {
        let nan = f64::NAN;
        let cases: Vec<(pb::SessionConfig, &str)> = vec![
            (
                session(mpc(pb::MpcSettings {
                    horizon: Some(1),
                    ..Default::default()
                })),
                "config.mpc.horizon",
            ),
            (
                session(mpc(pb::MpcSettings {
                    horizon: Some(201),
                    ..Default::default()
                })),
                "config.mpc.horizon",
            ),
            (
                session(mpc(pb::MpcSettings {
                    dt: Some(0.0),
                    ..Default::default()
                })),
                "config.mpc.dt",
            ),
            (
                session(mpc(pb::MpcSettings {
                    dt: Some(1.5),
                    ..Default::default()
                })),
                "config.mpc.dt",
            ),
            (
                session(mpc(pb::MpcSettings {
                    dt: Some(nan),
                    ..Default::default()
                })),
                "config.mpc.dt",
            ),
            (
                session(mpc(pb::MpcSettings {
                    substeps: Some(0),
                    ..Default::default()
                })),
                "config.mpc.substeps",
            ),
            (
                session(mpc(pb::MpcSettings {
                    q: vec![1.0, 1.0],
                    ..Default::default()
                })),
                "config.mpc.q",
            ),
            (
                session(mpc(pb::MpcSettings {
                    q: vec![1.0, -1.0, 0.0],
                    ..Default::default()
                })),
                "config.mpc.q[1]",
            ),
            (
                session(mpc(pb::MpcSettings {
                    q: vec![1.0, f64::INFINITY, 0.0],
                    ..Default::default()
                })),
                "config.mpc.q[1]",
            ),
            (
                session(mpc(pb::MpcSettings {
                    r: vec![1.0],
                    ..Default::default()
                })),
                "config.mpc.r",
            ),
            (
                session(mpc(pb::MpcSettings {
                    r: vec![1.0, nan],
                    ..Default::default()
                })),
                "config.mpc.r[1]",
            ),
            (
                session(mpc(pb::MpcSettings {
                    phi_max_deg: Some(95.0),
                    ..Default::default()
                })),
                "config.mpc.phi_max_deg",
            ),
            (
                session(mpc(pb::MpcSettings {
                    d_margin: Some(0.4),
                    ..Default::default()
                })),
                "config.mpc.d_margin",
            ),
            (
                session(mpc(pb::MpcSettings {
                    min_push_force: Some(-1.0),
                    ..Default::default()
                })),
                "config.mpc.min_push_force",
            ),
            (
                // Faster than the robot can go (v_max 0.3 by default).
                session(mpc(pb::MpcSettings {
                    route_speed: Some(0.35),
                    ..Default::default()
                })),
                "config.mpc.route_speed",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_radius: Some(0.0),
                    ..Default::default()
                })),
                "config.mpc.route_radius",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_weight: Some(-1.0),
                    ..Default::default()
                })),
                "config.mpc.route_weight",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_finish_length: Some(-0.1),
                    ..Default::default()
                })),
                "config.mpc.route_finish_length",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_finish_factor: Some(0.5),
                    ..Default::default()
                })),
                "config.mpc.route_finish_factor",
            ),
            (
                // Faster than the robot can go (v_max 0.3 by default).
                session(mpc(pb::MpcSettings {
                    route_cruise_speed: Some(0.35),
                    ..Default::default()
                })),
                "config.mpc.route_cruise_speed",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_cruise_speed: Some(0.0),
                    ..Default::default()
                })),
                "config.mpc.route_cruise_speed",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_approach_length: Some(-0.1),
                    ..Default::default()
                })),
                "config.mpc.route_approach_length",
            ),
            (
                session(mpc(pb::MpcSettings {
                    route_terminal_weight: Some(-0.001),
                    ..Default::default()
                })),
                "config.mpc.route_terminal_weight",
            ),
            (
                session(mpc(pb::MpcSettings {
                    delay_periods: Some(6),
                    ..Default::default()
                })),
                "config.mpc.delay_periods",
            ),
            (
                session(mpc(pb::MpcSettings {
                    deadline_ms: Some(0.0),
                    ..Default::default()
                })),
                "config.mpc.deadline_ms",
            ),
            (
                session(mpc(pb::MpcSettings {
                    max_iter: Some(0),
                    ..Default::default()
                })),
                "config.mpc.max_iter",
            ),
            (
                session(mpc(pb::MpcSettings {
                    warm_iterations: Some(10_001),
                    ..Default::default()
                })),
                "config.mpc.warm_iterations",
            ),
            (
                session(mpc(pb::MpcSettings {
                    cold_iterations: Some(u32::MAX),
                    ..Default::default()
                })),
                "config.mpc.cold_iterations",
            ),
            (
                session(mpc(pb::MpcSettings {
                    truncate_violation: Some(f64::NAN),
                    ..Default::default()
                })),
                "config.mpc.truncate_violation",
            ),
            (
                session(mpc(pb::MpcSettings {
                    tol: Some(-1e-6),
                    ..Default::default()
                })),
                "config.mpc.tol",
            ),
            (
                session(mpc(pb::MpcSettings {
                    stage_position_weight: Some(nan),
                    ..Default::default()
                })),
                "config.mpc.stage_position_weight",
            ),
            (
                session(mpc(pb::MpcSettings {
                    contact_angle_weight: Some(-0.01),
                    ..Default::default()
                })),
                "config.mpc.contact_angle_weight",
            ),
            (
                session(mpc(pb::MpcSettings {
                    hessian: 9,
                    ..Default::default()
                })),
                "config.mpc.hessian",
            ),
            (
                session(mpc(pb::MpcSettings {
                    mode: 7,
                    ..Default::default()
                })),
                "config.mpc.mode",
            ),
            (
                session(mpc(pb::MpcSettings {
                    stable_contact_mu: Some(nan),
                    ..Default::default()
                })),
                "config.mpc.stable_contact_mu",
            ),
            (
                session(robot(pb::RobotParams {
                    radius: Some(0.0),
                    ..Default::default()
                })),
                "config.robot.radius",
            ),
            (
                session(robot(pb::RobotParams {
                    v_max: Some(-0.3),
                    ..Default::default()
                })),
                "config.robot.v_max",
            ),
            (
                session(robot(pb::RobotParams {
                    omega_max: Some(nan),
                    ..Default::default()
                })),
                "config.robot.omega_max",
            ),
            (
                session(robot(pb::RobotParams {
                    a_max: Some(f64::INFINITY),
                    ..Default::default()
                })),
                "config.robot.a_max",
            ),
            (
                session(robot(pb::RobotParams {
                    xi_max: Some(0.0),
                    ..Default::default()
                })),
                "config.robot.xi_max",
            ),
            (
                session(object(pb::ObjectParams {
                    depth: Some(0.0),
                    ..Default::default()
                })),
                "config.object.depth",
            ),
            (
                session(object(pb::ObjectParams {
                    width: Some(-1.0),
                    ..Default::default()
                })),
                "config.object.width",
            ),
            (
                session(object(pb::ObjectParams {
                    mass: Some(0.0),
                    ..Default::default()
                })),
                "config.object.mass",
            ),
            (
                session(object(pb::ObjectParams {
                    inertia: Some(0.0),
                    ..Default::default()
                })),
                "config.object.inertia",
            ),
            (
                session(object(pb::ObjectParams {
                    mu: Some(-0.1),
                    ..Default::default()
                })),
                "config.object.mu",
            ),
            (
                session(object(pb::ObjectParams {
                    friction_steepness: Some(nan),
                    ..Default::default()
                })),
                "config.object.friction_steepness",
            ),
            (
                session(object(pb::ObjectParams {
                    contact_mu: Some(1.2),
                    ..Default::default()
                })),
                "config.object.contact_mu",
            ),
            (
                session(object(pb::ObjectParams {
                    contact_steepness: Some(500.0),
                    ..Default::default()
                })),
                "config.object.contact_steepness",
            ),
            (
                // Within its range, but too grippy for so light a yaw.
                session(object(pb::ObjectParams {
                    contact_mu: Some(0.9),
                    inertia: Some(0.003),
                    ..Default::default()
                })),
                "config.object.contact_mu",
            ),
            (
                session(object(pb::ObjectParams {
                    friction_model: 5,
                    ..Default::default()
                })),
                "config.object.friction_model",
            ),
            (
                pb::SessionConfig {
                    goal_tolerance: Some(0.0),
                    ..session(pb::Config::default())
                },
                "goal_tolerance",
            ),
            (
                pb::SessionConfig {
                    contact_tolerance: Some(nan),
                    ..session(pb::Config::default())
                },
                "contact_tolerance",
            ),
            (
                pb::SessionConfig {
                    on_miss: 9,
                    ..session(pb::Config::default())
                },
                "on_miss",
            ),
            (
                pb::SessionConfig {
                    max_reroute_travel: Some(-1.0),
                    ..session(pb::Config::default())
                },
                "max_reroute_travel",
            ),
            (
                pb::SessionConfig {
                    goal: Some(pb::Goal {
                        x: nan,
                        y: 0.0,
                        theta: 0.0,
                    }),
                    ..session(pb::Config::default())
                },
                "goal.x",
            ),
            (
                pb::SessionConfig {
                    goal: Some(pb::Goal {
                        x: 0.0,
                        y: 1e300,
                        theta: 0.0,
                    }),
                    ..session(pb::Config::default())
                },
                "goal.y",
            ),
        ];
        for (s, field) in &cases {
            assert_eq!(err_field(s), *field, "{s:?}");
        }
    }

    fn obs() -> pb::Observation {
        let p = |x| {
            Some(pb::Pose2D {
                x,
                y: 0.0,
                theta: 0.0,
            })
        };
        pb::Observation {
            client_time: 1.0,
            seq: 7,
            robot: p(0.0),
            v: 0.1,
            omega: 0.0,
            object: p(0.46),
            object_twist: None,
        }
    }

    #[test]
    fn bad_observations_name_their_field() {
        let nan = f64::NAN;
        let ok = observation(&obs()).unwrap();
        assert_eq!(ok.seq, 7);
        assert_eq!(ok.observation.object, [0.46, 0.0, 0.0]);
        let cases: Vec<(pb::Observation, &str)> = vec![
            (
                pb::Observation {
                    client_time: nan,
                    ..obs()
                },
                "observation.client_time",
            ),
            (
                pb::Observation {
                    robot: None,
                    ..obs()
                },
                "observation.robot",
            ),
            (
                pb::Observation {
                    object: None,
                    ..obs()
                },
                "observation.object",
            ),
            (
                pb::Observation {
                    v: f64::INFINITY,
                    ..obs()
                },
                "observation.v",
            ),
            (
                pb::Observation {
                    omega: nan,
                    ..obs()
                },
                "observation.omega",
            ),
            (
                pb::Observation {
                    robot: Some(pb::Pose2D {
                        x: 0.0,
                        y: 0.0,
                        theta: nan,
                    }),
                    ..obs()
                },
                "observation.robot.theta",
            ),
            (
                pb::Observation {
                    object: Some(pb::Pose2D {
                        x: 2e6,
                        y: 0.0,
                        theta: 0.0,
                    }),
                    ..obs()
                },
                "observation.object.x",
            ),
            (
                pb::Observation {
                    object_twist: Some(pb::Twist2D {
                        vx: 0.0,
                        vy: nan,
                        omega: 0.0,
                    }),
                    ..obs()
                },
                "observation.object_twist.vy",
            ),
        ];
        for (o, field) in &cases {
            assert_eq!(observation(o).unwrap_err().field, *field, "{o:?}");
        }
        assert_eq!(
            goal(&pb::Goal {
                x: 0.0,
                y: 0.0,
                theta: nan
            })
            .unwrap_err()
            .field,
            "goal.theta"
        );
    }

    fn state9() -> Option<pb::State> {
        Some(pb::State {
            values: vec![0.0; 9],
        })
    }

    #[test]
    fn bad_plan_and_simulate_requests_name_their_field() {
        let d = ProtoDefaults::default();
        let goal = Some(pb::Goal {
            x: 1.0,
            y: 0.0,
            theta: 0.0,
        });
        let plan = |state, goal, config| pb::PlanRequest {
            config,
            state,
            goal,
        };
        assert!(PlanInput::from_proto(&plan(state9(), goal, None), &d).is_ok());
        let cases = vec![
            (plan(None, goal, None), "state.values"),
            (
                plan(
                    Some(pb::State {
                        values: vec![0.0; 8],
                    }),
                    goal,
                    None,
                ),
                "state.values",
            ),
            (
                plan(
                    Some(pb::State {
                        values: vec![0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                    }),
                    goal,
                    None,
                ),
                "state.values[2]",
            ),
            (plan(state9(), None, None), "goal"),
            (
                plan(
                    state9(),
                    goal,
                    Some(mpc(pb::MpcSettings {
                        horizon: Some(0),
                        ..Default::default()
                    })),
                ),
                "config.mpc.horizon",
            ),
        ];
        for (r, field) in &cases {
            assert_eq!(
                PlanInput::from_proto(r, &d).unwrap_err().field,
                *field,
                "{r:?}"
            );
        }

        let u = |a, xi| pb::ControlInput { a, xi };
        let sim = |x0, controls, dt| pb::SimulateRequest {
            config: None,
            x0,
            controls,
            dt,
        };
        let ok = SimulateInput::from_proto(&sim(state9(), vec![u(0.1, 0.0)], 0.1), &d).unwrap();
        assert_eq!(ok.controls, vec![[0.1, 0.0]]);
        let cases = vec![
            (sim(None, vec![], 0.1), "x0.values"),
            (sim(state9(), vec![], 0.0), "dt"),
            (sim(state9(), vec![], -0.1), "dt"),
            (sim(state9(), vec![], f64::NAN), "dt"),
            (sim(state9(), vec![], 5.0), "dt"),
            (
                sim(state9(), vec![u(0.0, 0.0), u(f64::NAN, 0.0)], 0.1),
                "controls[1].a",
            ),
            (
                sim(state9(), vec![u(0.0, f64::INFINITY)], 0.1),
                "controls[0].xi",
            ),
            (
                sim(
                    Some(pb::State {
                        values: vec![0.0, 0.0, 0.0, 1e6, 1e6, 0.0, 0.0, 0.0, 0.0],
                    }),
                    vec![u(0.0, 0.0)],
                    0.1,
                ),
                "x0.values[3]",
            ),
            (sim(state9(), vec![u(5e3, 0.0)], 0.1), "controls[0].a"),
            (sim(state9(), vec![u(0.0, 0.0); 601], 1.0), "controls"),
            (
                pb::SimulateRequest {
                    config: Some(object(pb::ObjectParams {
                        inertia: Some(1e-6),
                        ..Default::default()
                    })),
                    ..sim(state9(), vec![u(0.0, 0.0)], 0.1)
                },
                "config.object.inertia",
            ),
            (
                sim(state9(), vec![u(0.0, 0.0); MAX_SIMULATE_CONTROLS + 1], 0.1),
                "controls",
            ),
        ];
        for (r, field) in &cases {
            assert_eq!(SimulateInput::from_proto(r, &d).unwrap_err().field, *field);
        }
    }

    fn waypoints(points: &[(f64, f64)]) -> Vec<pb::Waypoint> {
        points
            .iter()
            .map(|&(x, y)| pb::Waypoint { x, y, theta: None })
            .collect()
    }

    fn path_session(p: pb::Path) -> pb::SessionConfig {
        pb::SessionConfig {
            path: Some(p),
            ..Default::default()
        }
    }

    #[test]
    fn a_path_bending_tighter_than_the_robot_can_push_round_is_refused() {
        let config = Config::default();
        // lever 0.463 m, φ_max 60°: 0.267 m.
        let radius = 1.0 / config.tightest_pushable_curvature();
        assert!((radius - 0.463 / 3f64.sqrt()).abs() < 1e-3, "{radius}");
        let arc = |r: f64| pb::Path {
            points: crate::path::BoxPath::along_arcs(
                [0.0, 0.0, 0.0],
                &[(0.0, 0.5), (1.0 / r, 1.0)],
            )
            .iter()
            .map(|p| pb::Waypoint {
                x: p[0],
                y: p[1],
                theta: None,
            })
            .collect(),
            ..Default::default()
        };
        assert!(path(&arc(0.5), &config).is_ok());
        assert!(path(&arc(1.1 * radius), &config).is_ok());
        let e = path(&arc(0.9 * radius), &config).unwrap_err();
        assert_eq!(e.field, "path.points");
        assert!(e.reason.contains("bends to a radius of 0.24"), "{e}");
    }

    #[test]
    fn a_path_session_has_the_last_waypoint_as_its_goal() {
        let mut points = waypoints(&[(0.5, 0.0), (1.5, 0.0), (1.5, 1.0)]);
        points[2].theta = Some(0.3);
        let s = SessionSetup::from_proto(
            &path_session(pb::Path {
                points,
                speed: Some(0.2),
                finish: pb::PathFinish::Hold as i32,
            }),
            &ProtoDefaults::default(),
        )
        .unwrap();
        assert_eq!(s.goal, Goal([1.5, 1.0, 0.3]));
        let p = s.path.unwrap();
        assert_eq!((p.length(), p.speed()), (2.0, 0.2));
        assert_eq!(p.finish(), PathFinish::Hold);
        // The canonical message reads back as the same path.
        assert_eq!(path_from_proto(&path_to_proto(&p), &s.config).unwrap(), *p);
        let unset = SessionSetup::from_proto(
            &path_session(pb::Path {
                points: waypoints(&[(0.0, 0.0), (1.0, 0.0)]),
                ..Default::default()
            }),
            &ProtoDefaults::default(),
        )
        .unwrap();
        let p = unset.path.unwrap();
        assert_eq!(
            (p.speed(), p.finish()),
            (DEFAULT_PATH_SPEED, PathFinish::Stop)
        );
    }

    #[test]
    fn bad_paths_name_their_field() {
        let ok = || pb::Path {
            points: waypoints(&[(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)]),
            speed: Some(0.2),
            finish: 0,
        };
        let mut nan_point = ok();
        nan_point.points[1].y = f64::NAN;
        let mut bad_theta = ok();
        bad_theta.points[2].theta = Some(f64::INFINITY);
        let mut repeated = ok();
        repeated.points[2] = repeated.points[1];
        let too_many = pb::Path {
            points: (0..=crate::path::MAX_PATH_POINTS)
                .map(|i| pb::Waypoint {
                    x: i as f64,
                    y: 0.0,
                    theta: None,
                })
                .collect(),
            ..ok()
        };
        let cases = [
            (nan_point, "path.points[1].y"),
            (bad_theta, "path.points[2].theta"),
            (repeated, "path.points[2]"),
            (too_many, "path.points"),
            (
                pb::Path {
                    points: waypoints(&[(0.0, 0.0)]),
                    ..ok()
                },
                "path.points",
            ),
            (
                pb::Path {
                    speed: Some(0.0),
                    ..ok()
                },
                "path.speed",
            ),
            (
                pb::Path {
                    speed: Some(0.31),
                    ..ok()
                },
                "path.speed",
            ),
            (pb::Path { finish: 7, ..ok() }, "path.finish"),
        ];
        for (p, field) in cases {
            assert_eq!(err_field(&path_session(p.clone())), field, "{p:?}");
            let e = path(&p, &Config::default()).unwrap_err();
            assert_eq!(e.field, field);
        }
        let both = pb::SessionConfig {
            goal: Some(pb::Goal::default()),
            ..path_session(ok())
        };
        assert_eq!(err_field(&both), "path");
    }
}
