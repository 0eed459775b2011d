//! An independent physics plant: a rigid-body simulation (rapier3d, f32)
//! of a kinematic cylindrical robot pushing a dynamic box that rests under
//! gravity on a static floor with Coulomb friction.
//!
//! It shares nothing with the controller's model but the parameter structs
//! and the geometry conventions of docs/model.md (robot pose, object pose, the
//! pushed face at object-frame `x = -depth/2`); the model is used only to
//! lay out the initial scene from a model state.
//!
//! The scene, in a z-up world frame whose x-y plane is the model's plane:
//! - **Floor**: a fixed cuboid whose top face is `z = 0`.
//! - **Box**: a dynamic cuboid `depth × width × box_height` (its own x, y,
//!   z), mass `object.mass`, yaw inertia `object.inertia()` (uniform
//!   density unless overridden), resting on the floor under gravity
//!   [`GRAVITY`]: rapier's contact solver carries its weight on the four
//!   bottom corners. Its tilt (rotation about x and y) is locked by
//!   default ([`PhysicsSettings::lock_tilt`]): the paper's model is planar,
//!   and a locked tilt keeps the box from rocking on solver noise; the
//!   friction then sees the weight spread evenly over the corners (the
//!   model's `m g / 4`). Unlocked, the box can tip and the load shifts
//!   towards its front as it is pushed.
//! - **Robot**: a kinematic (position-based) cylinder of radius
//!   `robot.radius`, spanning the box's height from 10 % to 90 %. It moves
//!   by unicycle kinematics and never feels the box (a velocity-controlled
//!   base); collision groups keep it off the floor.
//!
//! Floor friction is Coulomb friction with the normal forces of those
//! contacts. By default ([`FloorFriction::Exact`]) this plant solves it
//! itself, exactly, as an implicit impulse on the box before each rapier
//! step (with the normal forces of the step before; a first-order
//! splitting, 0.7 mm and 0.07° off the 1920 Hz result after a 2 s
//! off-centre turning push at the default 240 Hz); rapier's own friction
//! solvers, which are measurably off (see [`FloorFriction`]), remain
//! selectable for comparison.
//!
//! Friction coefficients: every collider uses the `Multiply` combine rule
//! (rapier applies the higher-priority rule of the two colliders, and all
//! three agree). The box's own friction is 1, the floor's `object.mu` (0
//! with [`FloorFriction::Exact`], which applies `object.mu` itself), the
//! robot's `contact_mu`, so the box-floor pair gets `1 · μ` and the
//! robot-box pair `1 · contact_mu`. [`PhysicsPlant::contact_friction`]
//! reads back what rapier's solver uses. Restitution is 0 everywhere.
//!
//! Robot velocity loop: each control period, the robot applies the
//! constant accelerations that would reach the command at the end of the
//! period, clamped to `±a_max` and `±xi_max` (the model's
//! `track_velocity` convention, clamped; the command itself is not
//! clamped to `v_max`, `ω_max`). The pose is integrated per physics step
//! exactly in heading (quadratic in time) and by Simpson's rule in
//! position (exact for constant speed and turn rate), in f64; the f32
//! pose is handed to rapier as the next kinematic position, so the
//! contact sees the robot's true velocity.

use freepush_model::params::check_range;
use freepush_model::ParamError;
use serde::{Deserialize, Serialize};

/// Settings of the physics plant (`plant.physics` in a configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsSettings {
    /// Coulomb friction coefficient between the robot and the box's face.
    /// Default 0.1 (a smooth bumper; the model assumes 0). Range [0, 2].
    pub contact_mu: f64,
    /// Height of the box, m. Default 0.4 (the paper's test box). Range
    /// [0.01, 5].
    pub box_height: f64,
    /// Longest physics step, s; each control period is split into
    /// `ceil(dt / timestep)` equal steps. Default 1/240 (240 Hz: 24 steps per
    /// 0.1 s period). Range [1e-4, 0.05].
    pub timestep: f64,
    /// Constraint-solver iterations (rapier's soft-TGS substeps) per physics
    /// step. Default 4 (rapier's default). Range [1, 64].
    pub solver_iterations: u32,
    /// Locks the box's rotation about the horizontal axes (no tipping), so
    /// the scene is planar like the model. Default true.
    pub lock_tilt: bool,
    /// How the floor's friction on the box is solved. Default `exact`.
    pub floor_friction: FloorFriction,
}

/// How the floor's Coulomb friction on the box is computed.
///
/// Rapier's own solvers are off for a sliding box: its per-point Coulomb
/// model projects each point's friction onto its cone in impulse space,
/// which is not the direction of maximal dissipation when the point's
/// effective mass is anisotropic (any point off the centre of mass of a
/// body free to turn); for the paper's box sliding straight, the friction
/// force settles at 0.81 μ m g (0.90 with the tilt free), so a launched
/// box slides 23 % too far. Its simplified model is exact for pure sliding
/// and nearly so for pure spinning, but bounds force and torque
/// independently, so a box launched at 0.5 m/s spinning at 2 rad/s turns
/// only 54 % as far as under Coulomb friction before it stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FloorFriction {
    /// Implicit Coulomb friction at the box's floor contact points, with
    /// the normal forces rapier computed for them: before each physics
    /// step, the box's planar velocity becomes the exact minimiser of
    /// `½ |V⁺ - V|²_M + Σ μ N_i h |u_i(V⁺)|` (`u_i` the velocity of contact
    /// point `i`), i.e. every sliding point's friction is `μ N_i` against
    /// its own slip and every sticking point stays put. Rapier's friction
    /// coefficient for the pair is 0.
    #[default]
    Exact,
    /// Rapier's per-point Coulomb friction (`FrictionModel::Coulomb`).
    RapierCoulomb,
    /// Rapier's simplified friction: one friction point at the centre of
    /// the contact patch plus a twist constraint (`FrictionModel::Simplified`).
    RapierTwist,
}

impl Default for PhysicsSettings {
    fn default() -> Self {
        Self {
            contact_mu: 0.1,
            box_height: 0.4,
            timestep: 1.0 / 240.0,
            solver_iterations: 4,
            lock_tilt: true,
            floor_friction: FloorFriction::Exact,
        }
    }
}

impl PhysicsSettings {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("plant.physics.contact_mu", self.contact_mu, 0.0, 2.0)?;
        check_range("plant.physics.box_height", self.box_height, 0.01, 5.0)?;
        check_range("plant.physics.timestep", self.timestep, 1e-4, 0.05)?;
        check_range(
            "plant.physics.solver_iterations",
            f64::from(self.solver_iterations),
            1.0,
            64.0,
        )
    }
}

/// Effective friction coefficients of the solver's contact manifolds, as
/// rapier combined them; `None` where the pair is not in contact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactFriction {
    /// Robot against the box.
    pub robot_box: Option<f64>,
    /// Box against the floor.
    pub box_floor: Option<f64>,
}

// The rigid-body simulation itself needs rapier3d (the `physics` feature,
// on by default); its settings do not, so every build can read and check
// them.
#[cfg(feature = "physics")]
mod engine;
#[cfg(feature = "physics")]
pub use engine::PhysicsPlant;
