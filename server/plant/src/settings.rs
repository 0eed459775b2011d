//! Which plant a closed-loop run uses and how it differs from the
//! controller's belief: the plant settings of bench, demo and load test,
//! with their defaults and validation, and the one place plants are built.

use freepush_model::{Model, ObjectParams, ParamError, RobotParams, State};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::model::ModelPlant;
#[cfg(feature = "physics")]
use crate::physics::PhysicsPlant;
use crate::physics::PhysicsSettings;
use crate::sensing::{Sensed, SensingSettings};
use crate::Plant;

/// The world a closed-loop run pushes in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlantKind {
    /// The independent rigid-body plant (rapier3d, Coulomb floor friction).
    /// The default: it is the honest case.
    #[default]
    Physics,
    /// The controller's own model, integrated finely.
    Model,
}

impl PlantKind {
    pub const ALL: [PlantKind; 2] = [PlantKind::Physics, PlantKind::Model];

    pub fn as_str(self) -> &'static str {
        match self {
            PlantKind::Physics => "physics",
            PlantKind::Model => "model",
        }
    }
}

impl std::str::FromStr for PlantKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown plant `{s}`, expected physics or model"))
    }
}

/// How far the true box is from the controller's: mass and ground
/// friction each scaled by a factor drawn uniformly from
/// `[1 - fraction, 1 + fraction]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Mismatch {
    /// Largest relative error of mass and μ. Default 0 (the true box is the
    /// controller's). Range [0, 0.9].
    pub fraction: f64,
    /// Seed of the draw. Default 0.
    pub seed: u64,
}

impl Default for Mismatch {
    fn default() -> Self {
        Self {
            fraction: 0.0,
            seed: 0,
        }
    }
}

impl Mismatch {
    pub fn validate(&self) -> Result<(), ParamError> {
        freepush_model::params::check_range("plant.mismatch.fraction", self.fraction, 0.0, 0.9)
    }

    /// The true box for a controller that believes `object`.
    pub fn apply(&self, object: &ObjectParams) -> ObjectParams {
        if self.fraction == 0.0 {
            return *object;
        }
        let mut rng = rand::rngs::SmallRng::seed_from_u64(self.seed);
        let mut factor = || 1.0 + self.fraction * (2.0 * rng.random::<f64>() - 1.0);
        let mut truth = *object;
        truth.mass *= factor();
        truth.mu *= factor();
        // A given inertia belongs to the given mass: scale it along.
        truth.inertia = object.inertia.map(|i| i * truth.mass / object.mass);
        truth
    }
}

/// Everything that makes a plant: which one, its own settings, how the
/// true box differs from the controller's, and what the robot senses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct PlantSettings {
    /// Default `physics`.
    pub kind: PlantKind,
    pub physics: PhysicsSettings,
    pub mismatch: Mismatch,
    pub sensing: SensingSettings,
}

impl PlantSettings {
    /// Perfect sensing, the controller's own parameters.
    pub fn nominal(kind: PlantKind) -> Self {
        Self {
            kind,
            ..Self::default()
        }
    }

    /// The "realistic" rows of the bench (issue 8): pose noise σ = 2 mm /
    /// 0.5°, no twist, one period of actuation delay, and mass and μ drawn
    /// ±20 % with the given seed.
    pub fn realistic(kind: PlantKind, seed: u64) -> Self {
        Self {
            kind,
            physics: PhysicsSettings::default(),
            mismatch: Mismatch {
                fraction: 0.2,
                seed,
            },
            sensing: SensingSettings {
                seed,
                ..SensingSettings::realistic()
            },
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        self.physics.validate()?;
        self.mismatch.validate()?;
        self.sensing.validate()
    }

    /// The plant for a controller that believes `robot` and `object`,
    /// starting at `start` and stepping `dt` per command.
    pub fn build(
        &self,
        robot: &RobotParams,
        object: &ObjectParams,
        start: &State,
        dt: f64,
    ) -> Result<Box<dyn Plant>, ParamError> {
        self.validate()?;
        let truth = self.mismatch.apply(object);
        let inner: Box<dyn Plant> = match self.kind {
            PlantKind::Model => Box::new(ModelPlant::new(Model::new(*robot, truth), *start, dt)),
            #[cfg(feature = "physics")]
            PlantKind::Physics => {
                Box::new(PhysicsPlant::new(robot, &truth, &self.physics, start, dt)?)
            }
            #[cfg(not(feature = "physics"))]
            PlantKind::Physics => {
                return Err(ParamError::new(
                    "plant",
                    "this build has no physics plant (the `physics` feature of freepush-plant, \
                     the `demo` feature of freepush-client)",
                ))
            }
        };
        Ok(Box::new(Sensed::new(inner, &self.sensing)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(not(feature = "physics"))]
    #[test]
    fn without_the_physics_feature_a_physics_plant_is_refused_by_name() {
        let robot = RobotParams::default();
        let object = ObjectParams::default();
        let start = [0.0; freepush_model::NX];
        let e = PlantSettings::nominal(PlantKind::Physics)
            .build(&robot, &object, &start, 0.1)
            .err()
            .expect("refused");
        assert_eq!(e.field, "plant");
        assert!(PlantSettings::nominal(PlantKind::Model)
            .build(&robot, &object, &start, 0.1)
            .is_ok());
    }

    #[test]
    fn mismatch_stays_within_its_fraction_and_is_repeatable() {
        let nominal = ObjectParams::default();
        let m = Mismatch {
            fraction: 0.2,
            seed: 7,
        };
        let a = m.apply(&nominal);
        assert_eq!(a, m.apply(&nominal));
        assert!((a.mass / nominal.mass - 1.0).abs() <= 0.2);
        assert!((a.mu / nominal.mu - 1.0).abs() <= 0.2);
        assert_ne!(a, nominal);
        assert_eq!(Mismatch::default().apply(&nominal), nominal);
        let other = Mismatch { seed: 8, ..m }.apply(&nominal);
        assert_ne!(a.mass, other.mass);
    }

    #[test]
    fn kinds_parse_and_validation_names_fields() {
        assert_eq!("model".parse::<PlantKind>(), Ok(PlantKind::Model));
        assert!("mujoco".parse::<PlantKind>().is_err());
        let bad = PlantSettings {
            mismatch: Mismatch {
                fraction: 2.0,
                seed: 0,
            },
            ..PlantSettings::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "plant.mismatch.fraction");
        PlantSettings::default().validate().unwrap();
        PlantSettings::realistic(PlantKind::Physics, 3)
            .validate()
            .unwrap();
    }
}
