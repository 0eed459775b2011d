//! Simulated worlds for closed-loop runs, shared by the server's bench and
//! demo and by the client's demo and load test. Nothing here links a
//! solver.
//!
//! A [`Plant`] takes one velocity command per control period and reports
//! what a perfect sensor would see. Two plants exist:
//! - [`model::ModelPlant`] integrates the controller's own model finely
//!   (its parameters may differ from the controller's);
//! - `physics::PhysicsPlant` is an independent rigid-body simulation
//!   (rapier3d) with Coulomb floor friction, sharing nothing with the model.
//!
//! `sensing` wraps any plant with what a real robot stack measures: pose
//! noise, no twist, actuation delay.

pub mod model;
pub mod physics;
pub mod sensing;
pub mod settings;

#[cfg(feature = "physics")]
pub use physics::PhysicsPlant;
pub use physics::PhysicsSettings;
pub use sensing::{Sensed, SensingSettings};

pub use settings::{Mismatch, PlantKind, PlantSettings};

use freepush_model::Observation;

/// A simulated robot pushing a box, advanced one control period at a time.
pub trait Plant: Send {
    /// Applies the velocity command `(v, ω)` for one control period.
    fn step(&mut self, v: f64, omega: f64);
    /// What a perfect sensor reports now: both poses, the robot's `(v, ω)`
    /// and the object's world-frame twist, stamped with [`Plant::time`].
    fn observe(&self) -> Observation;
    /// The true poses and velocities, whatever the sensing: what a run is
    /// judged and drawn by. The same as [`Plant::observe`] unless a
    /// sensing wrapper degrades the observation.
    fn truth(&self) -> Observation {
        self.observe()
    }
    /// Simulated time since the start, s.
    fn time(&self) -> f64;
    /// Control period, s.
    fn dt(&self) -> f64;
    /// The object's true pose `[x, y, θ]`.
    fn object_pose(&self) -> [f64; 3] {
        self.observe().object
    }
}

impl<P: Plant + ?Sized> Plant for Box<P> {
    fn step(&mut self, v: f64, omega: f64) {
        (**self).step(v, omega)
    }
    fn observe(&self) -> Observation {
        (**self).observe()
    }
    fn truth(&self) -> Observation {
        (**self).truth()
    }
    fn time(&self) -> f64 {
        (**self).time()
    }
    fn dt(&self) -> f64 {
        (**self).dt()
    }
    fn object_pose(&self) -> [f64; 3] {
        (**self).object_pose()
    }
}

/// An object goal `[x, y, 0]` `distance` m from the object's pose at `start`
/// (a model state), at `bearing_deg` (positive to the left) in the object's
/// own frame: how the bench, the demos and the load test place goals.
pub fn relative_goal(
    model: &freepush_model::Model,
    start: &freepush_model::State,
    distance: f64,
    bearing_deg: f64,
) -> [f64; 3] {
    goal_from_pose(model.object_pose(start), distance, bearing_deg)
}

/// A goal `distance` m from the object pose `p` at `bearing_deg` in its frame.
pub fn goal_from_pose(p: [f64; 3], distance: f64, bearing_deg: f64) -> [f64; 3] {
    let b = bearing_deg.to_radians() + p[2];
    [p[0] + distance * b.cos(), p[1] + distance * b.sin(), 0.0]
}
