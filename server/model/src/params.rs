//! Physical parameters of the robot and the pushed object, with the paper's
//! test setup as defaults (MODEL.md section 6) and checked ranges.

use serde::{Deserialize, Serialize};

/// Gravitational acceleration used for the corner normal loads, m/s².
pub const GRAVITY: f64 = 9.81;

/// A parameter outside its valid range; `field` is the dotted path as in the
/// JSON configuration (for example `object.mass`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct ParamError {
    pub field: String,
    pub reason: String,
}

impl ParamError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Checks that `value` is finite and strictly positive.
pub fn check_positive(field: &str, value: f64) -> Result<(), ParamError> {
    if !value.is_finite() {
        Err(ParamError::new(
            field,
            format!("must be finite, got {value}"),
        ))
    } else if value <= 0.0 {
        Err(ParamError::new(field, format!("must be > 0, got {value}")))
    } else {
        Ok(())
    }
}

/// Checks that `value` is finite and not negative.
pub fn check_non_negative(field: &str, value: f64) -> Result<(), ParamError> {
    if !value.is_finite() {
        Err(ParamError::new(
            field,
            format!("must be finite, got {value}"),
        ))
    } else if value < 0.0 {
        Err(ParamError::new(field, format!("must be >= 0, got {value}")))
    } else {
        Ok(())
    }
}

/// The differential-drive robot: a disc, velocity controlled, with limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotParams {
    /// Disc radius, m. Default 0.27 (Tiago base).
    pub radius: f64,
    /// Forward speed limit, m/s (the robot never backs away: 0 ≤ v ≤ v_max). Default 0.3.
    pub v_max: f64,
    /// Turn-rate limit, rad/s (|ω| ≤ ω_max). Default 0.5.
    pub omega_max: f64,
    /// Linear acceleration limit, m/s². Default 0.5.
    pub a_max: f64,
    /// Angular acceleration limit, rad/s². Default 1.0.
    pub xi_max: f64,
}

impl Default for RobotParams {
    fn default() -> Self {
        Self {
            radius: 0.27,
            v_max: 0.3,
            omega_max: 0.5,
            a_max: 0.5,
            xi_max: 1.0,
        }
    }
}

impl RobotParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_positive("robot.radius", self.radius)?;
        check_positive("robot.v_max", self.v_max)?;
        check_positive("robot.omega_max", self.omega_max)?;
        check_positive("robot.a_max", self.a_max)?;
        check_positive("robot.xi_max", self.xi_max)
    }
}

/// How the ground friction at each corner depends on the corner velocity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FrictionModel {
    /// The paper's form: per world axis, `-μ f_n tanh(k v / 2)`.
    #[default]
    Tanh,
    /// Isotropic Coulomb, smoothed: `-μ f_n v / sqrt(|v|² + ε²)` with ε = 1/k.
    Isotropic,
}

/// The pushed box: a rectangle pushed on its face at object-frame x = -depth/2.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectParams {
    /// Extent along the object's x axis (the pushing direction), m. Default 0.386.
    pub depth: f64,
    /// Extent along the object's y axis (the pushed face's length), m. Default 0.585.
    pub width: f64,
    /// Mass, kg. Default 1.5.
    pub mass: f64,
    /// Yaw inertia about the centre, kg m². Default (absent or null): uniform
    /// density, `mass (depth² + width²) / 12`.
    pub inertia: Option<f64>,
    /// Ground friction coefficient μ_g. Default 0.4.
    pub mu: f64,
    /// Steepness k of the friction sigmoid, s/m. Default 1 (the paper's).
    pub friction_steepness: f64,
    /// Friction law. Default `tanh` (the paper's).
    pub friction_model: FrictionModel,
}

impl Default for ObjectParams {
    fn default() -> Self {
        Self {
            depth: 0.386,
            width: 0.585,
            mass: 1.5,
            inertia: None,
            mu: 0.4,
            friction_steepness: 1.0,
            friction_model: FrictionModel::Tanh,
        }
    }
}

impl ObjectParams {
    /// The yaw inertia in use (given, or that of a uniform box).
    pub fn inertia(&self) -> f64 {
        self.inertia
            .unwrap_or(self.mass * (self.depth * self.depth + self.width * self.width) / 12.0)
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        check_positive("object.depth", self.depth)?;
        check_positive("object.width", self.width)?;
        check_positive("object.mass", self.mass)?;
        if let Some(i) = self.inertia {
            check_positive("object.inertia", i)?;
        }
        check_non_negative("object.mu", self.mu)?;
        check_positive("object.friction_steepness", self.friction_steepness)
    }
}
