//! Settings of the MPC and the whole configuration as it appears in JSON
//! (`{"robot": …, "object": …, "mpc": …}`), with documented defaults and
//! validation that names the offending field.

use freepush_model::params::{check_non_negative, check_positive, ParamError};
use freepush_model::{Model, ObjectParams, RobotParams};
use serde::{Deserialize, Serialize};

/// How the OCP gives Ipopt the Hessian of the Lagrangian.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HessianStrategy {
    /// Exact second derivatives from second-order dual numbers.
    #[default]
    Exact,
    /// Ipopt's limited-memory quasi-Newton (L-BFGS) approximation.
    LimitedMemory,
}

/// Settings of the optimal control problem (MODEL.md section 5) and its solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcSettings {
    /// Number of intervals N. Default 50 (the paper uses 30, which stalls
    /// short of goals off the pushing axis; see BENCHMARKS.md). Range [2, 200].
    pub horizon: usize,
    /// Sampling time δt, s. Default 0.1. Range (0, 1].
    pub dt: f64,
    /// RK4 steps per interval in the OCP's dynamics. Default 1. Range [1, 20].
    pub substeps: usize,
    /// Terminal weight diag(Q) on the object pose `[x, y, θ]`. Default
    /// `[1, 1, 0]` (the goal is a position; heading free). The heading term
    /// is `2 (1 - cos Δθ)`, which is Δθ² near the goal and smooth everywhere.
    pub q: [f64; 3],
    /// Control weight diag(R) on `[a, ξ]`. Default `[1e-3, 1e-3]`.
    pub r: [f64; 2],
    /// Weight of the object's squared distance to the goal at every
    /// interval (a stage cost). Default 0.001: with the terminal cost alone
    /// the plan only has to arrive by the horizon's end and the robot
    /// creeps in; this small pull halves the time to the goal, while 0.005
    /// and more make greedy plans that stall (BENCHMARKS.md).
    pub stage_position_weight: f64,
    /// Bound on |φ|, the object's yaw relative to the robot, degrees.
    /// Default 60. Range (0, 90).
    pub phi_max_deg: f64,
    /// Margin kept from the face's ends: |d| ≤ width/2 - d_margin, m.
    /// Default 0.02 (so the paper's start at d = 0.25 m on the 0.585 m face
    /// is inside the bounds).
    pub d_margin: f64,
    /// When set, the path constraint f_n ≥ min_push_force (N) at every
    /// interval. Default none.
    pub min_push_force: Option<f64>,
    /// Wall-clock deadline of one control step (all solves it makes), ms.
    /// Default 50 (a 60 ms budget minus a margin for transport).
    pub deadline_ms: f64,
    /// Ipopt iteration limit per solve. Default 100.
    pub max_iter: u32,
    /// Hessian strategy. Default `exact` (faster and more robust than the
    /// limited-memory approximation in BENCHMARKS.md).
    pub hessian: HessianStrategy,
    /// Ipopt's convergence tolerance. Default 1e-4 (tighter costs
    /// iterations and buys nothing measurable in closed loop).
    pub tol: f64,
}

impl Default for MpcSettings {
    fn default() -> Self {
        Self {
            horizon: 50,
            dt: 0.1,
            substeps: 1,
            q: [1.0, 1.0, 0.0],
            r: [1e-3, 1e-3],
            stage_position_weight: 1e-3,
            phi_max_deg: 60.0,
            d_margin: 0.02,
            min_push_force: None,
            deadline_ms: 50.0,
            max_iter: 100,
            hessian: HessianStrategy::default(),
            tol: 1e-4,
        }
    }
}

impl MpcSettings {
    pub fn validate(&self) -> Result<(), ParamError> {
        if !(2..=200).contains(&self.horizon) {
            return Err(ParamError::new(
                "mpc.horizon",
                format!("must be in [2, 200], got {}", self.horizon),
            ));
        }
        check_positive("mpc.dt", self.dt)?;
        if self.dt > 1.0 {
            return Err(ParamError::new(
                "mpc.dt",
                format!("must be in (0, 1], got {}", self.dt),
            ));
        }
        if !(1..=20).contains(&self.substeps) {
            return Err(ParamError::new(
                "mpc.substeps",
                format!("must be in [1, 20], got {}", self.substeps),
            ));
        }
        for (i, q) in self.q.iter().enumerate() {
            check_non_negative(&format!("mpc.q[{i}]"), *q)?;
        }
        for (i, r) in self.r.iter().enumerate() {
            check_non_negative(&format!("mpc.r[{i}]"), *r)?;
        }
        check_non_negative("mpc.stage_position_weight", self.stage_position_weight)?;
        check_positive("mpc.phi_max_deg", self.phi_max_deg)?;
        if self.phi_max_deg >= 90.0 {
            return Err(ParamError::new(
                "mpc.phi_max_deg",
                format!("must be below 90, got {}", self.phi_max_deg),
            ));
        }
        check_non_negative("mpc.d_margin", self.d_margin)?;
        if let Some(f) = self.min_push_force {
            check_non_negative("mpc.min_push_force", f)?;
        }
        check_positive("mpc.deadline_ms", self.deadline_ms)?;
        if self.max_iter == 0 {
            return Err(ParamError::new("mpc.max_iter", "must be at least 1"));
        }
        check_positive("mpc.tol", self.tol)
    }
}

/// Everything a controller needs: the plant model and the MPC settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub robot: RobotParams,
    pub object: ObjectParams,
    pub mpc: MpcSettings,
}

impl Config {
    pub fn validate(&self) -> Result<(), ParamError> {
        self.robot.validate()?;
        self.object.validate()?;
        self.mpc.validate()?;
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
        Ok(())
    }

    pub fn model(&self) -> Model {
        Model::new(self.robot, self.object)
    }

    /// Bound on |d|, m.
    pub fn d_max(&self) -> f64 {
        self.object.width / 2.0 - self.mpc.d_margin
    }

    /// Bound on |φ|, rad.
    pub fn phi_max(&self) -> f64 {
        self.mpc.phi_max_deg.to_radians()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_parse_from_empty_json() {
        let c: Config = serde_json::from_str("{}").unwrap();
        assert_eq!(c, Config::default());
        c.validate().unwrap();
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            (r#"{"mpc": {"horizon": 1}}"#, "mpc.horizon"),
            (r#"{"mpc": {"dt": 1.5}}"#, "mpc.dt"),
            (r#"{"mpc": {"phi_max_deg": 95}}"#, "mpc.phi_max_deg"),
            (r#"{"mpc": {"q": [1, -1, 0]}}"#, "mpc.q[1]"),
            (r#"{"mpc": {"d_margin": 0.4}}"#, "mpc.d_margin"),
            (r#"{"robot": {"radius": 0}}"#, "robot.radius"),
            (r#"{"object": {"mu": -0.1}}"#, "object.mu"),
        ];
        for (json, field) in cases {
            let c: Config = serde_json::from_str(json).unwrap();
            assert_eq!(c.validate().unwrap_err().field, field, "{json}");
        }
    }

    #[test]
    fn unknown_fields_are_refused() {
        let err = serde_json::from_str::<Config>(r#"{"mpc": {"horizn": 3}}"#).unwrap_err();
        assert!(err.to_string().contains("horizn"), "{err}");
    }
}
