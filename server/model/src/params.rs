//! Physical parameters of the robot and the pushed object, with the paper's
//! test setup as defaults (docs/model.md section 6) and checked ranges.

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

    /// The same error one level down: `prefix.field` (`prefix` alone when
    /// the field is empty).
    pub fn under(mut self, prefix: &str) -> Self {
        if !prefix.is_empty() {
            self.field = if self.field.is_empty() {
                prefix.to_string()
            } else {
                format!("{prefix}.{}", self.field)
            };
        }
        self
    }
}

/// Checks that `value` is finite and in `[lo, hi]`. Every numeric setting
/// has such a range: far beyond anything physical, it keeps the model,
/// the integrators and the solver away from overflow and endless work.
pub fn check_range(field: &str, value: f64, lo: f64, hi: f64) -> Result<(), ParamError> {
    if !value.is_finite() {
        Err(ParamError::new(
            field,
            format!("must be finite, got {value}"),
        ))
    } else if !(lo..=hi).contains(&value) {
        Err(ParamError::new(
            field,
            format!("must be in [{lo}, {hi}], got {value}"),
        ))
    } else {
        Ok(())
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
    /// Ranges: radius [0.01, 5] m, v_max (0, 5] m/s, omega_max (0, 10]
    /// rad/s, a_max (0, 20] m/s², xi_max (0, 50] rad/s².
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("robot.radius", self.radius, 0.01, 5.0)?;
        for (field, value, hi) in [
            ("robot.v_max", self.v_max, 5.0),
            ("robot.omega_max", self.omega_max, 10.0),
            ("robot.a_max", self.a_max, 20.0),
            ("robot.xi_max", self.xi_max, 50.0),
        ] {
            check_positive(field, value)?;
            check_range(field, value, 0.0, hi)?;
        }
        Ok(())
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
    /// Steepness k of the friction sigmoid, s/m. Default 3, chosen on the
    /// physics plant (docs/decisions/friction-steepness.md): with the paper's k = 1 the
    /// model box coasts on after a push that a real floor stops at once
    /// (at 0.1 m/s the sigmoid gives 5 % of Coulomb friction, at k = 3
    /// 15 %), and the realistic rows missed four of thirteen goals by
    /// 6-7 cm; k = 3 reached all of them. Steeper (k = 10) is not better
    /// and needs more RK4 substeps.
    pub friction_steepness: f64,
    /// Friction law. Default `tanh` (the paper's).
    pub friction_model: FrictionModel,
    /// Coulomb friction coefficient μ_c between the robot and the pushed
    /// face (an extension of the paper, docs/model.md section 8, derived in
    /// the `dynamics` module): the robot sliding or turning along the face
    /// drags the box with `μ_c f_n` along it, smoothed by `tanh(k_c v / 2)`
    /// of the slip speed. Default 0, the paper's frictionless contact: on
    /// the physics plant (bumper μ 0.1), 0.05 removed the realistic rows'
    /// new routes but cost the S-curve its finish
    /// (docs/decisions/contact-friction.md). Range [0, 1], and at most
    /// `sqrt(8 I / (m depth²))` (see `validate`).
    pub contact_mu: f64,
    /// Steepness k_c of the contact friction's smoothing, s/m. Default 40:
    /// at the slip speeds of a push (2-8 cm/s) it gives 40-90 % of
    /// Coulomb friction. Range [0.01, 200].
    pub contact_steepness: f64,
}

impl Default for ObjectParams {
    fn default() -> Self {
        Self {
            depth: 0.386,
            width: 0.585,
            mass: 1.5,
            inertia: None,
            mu: 0.4,
            friction_steepness: 3.0,
            friction_model: FrictionModel::Tanh,
            contact_mu: 0.0,
            contact_steepness: 40.0,
        }
    }
}

impl ObjectParams {
    /// The yaw inertia in use (given, or that of a uniform box).
    pub fn inertia(&self) -> f64 {
        self.inertia
            .unwrap_or(self.mass * (self.depth * self.depth + self.width * self.width) / 12.0)
    }

    /// Ranges: depth and width [0.01, 10] m, mass [0.01, 10⁴] kg, inertia
    /// [10⁻⁶, 10⁵] kg m², mu [0, 5], friction_steepness [0.01, 1000] s/m,
    /// contact_mu [0, 1], contact_steepness [0.01, 200] s/m.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("object.depth", self.depth, 0.01, 10.0)?;
        check_range("object.width", self.width, 0.01, 10.0)?;
        check_range("object.mass", self.mass, 0.01, 1e4)?;
        if let Some(i) = self.inertia {
            check_range("object.inertia", i, 1e-6, 1e5)?;
        }
        check_range("object.mu", self.mu, 0.0, 5.0)?;
        check_range(
            "object.friction_steepness",
            self.friction_steepness,
            0.01,
            1000.0,
        )?;
        check_range("object.contact_mu", self.contact_mu, 0.0, 1.0)?;
        check_range(
            "object.contact_steepness",
            self.contact_steepness,
            0.01,
            200.0,
        )?;
        // With friction at the contact, the contact accelerations solve a
        // system whose determinant is `m (m d² + c m d depth/2 + I)`, `|c| ≤
        // μ_c`: it stays away from zero for every `d` only while
        // `m μ_c² depth² / 16 < I` (a box too light in yaw for its bumper
        // would be pushed into the paradox of a contact that jams).
        let jam = self.mass * self.contact_mu * self.contact_mu * self.depth * self.depth / 16.0;
        if 2.0 * jam > self.inertia() {
            return Err(ParamError::new(
                "object.contact_mu",
                format!(
                    "too grippy for the box's yaw inertia: needs mass · contact_mu² · depth² / 8 \
                     ≤ inertia ({:.3e} > {:.3e})",
                    2.0 * jam,
                    self.inertia()
                ),
            ));
        }
        Ok(())
    }
}
