//! The embedded plant: the pushed box simulated on the client side with
//! the model crate (no solver), and what a robot stack would measure of
//! it, as [`pb::Observation`]s.
//!
//! The robot's velocity loop tracks each command over one control period
//! ([`Model::track_velocity`], 10 RK4 substeps), as in the server's own
//! closed-loop simulation, so a push through gRPC and the offline
//! `freepush-server demo` follow the same physics.

use freepush_model::{Model, State, NX};
use freepush_proto::v1 as pb;

/// RK4 substeps per control period of the plant.
pub const PLANT_SUBSTEPS: usize = 10;

/// The simulated robot and box.
#[derive(Debug, Clone)]
pub struct Plant {
    pub model: Model,
    pub state: State,
    /// Control period, s.
    pub dt: f64,
    pub substeps: usize,
    /// Simulated time, s.
    pub time: f64,
}

impl Plant {
    /// A plant starting at `state`, stepping `dt` per command.
    pub fn new(model: Model, state: State, dt: f64) -> Self {
        Self {
            model,
            state,
            dt,
            substeps: PLANT_SUBSTEPS,
            time: 0.0,
        }
    }

    /// The standard start: robot at the origin facing +x, at rest, pushing
    /// the middle of the face (φ = 0, d = 0).
    pub fn at_origin(model: Model, dt: f64) -> Self {
        Self::new(model, [0.0; NX], dt)
    }

    /// Object pose `[x, y, θ]`.
    pub fn object_pose(&self) -> [f64; 3] {
        self.model.object_pose(&self.state)
    }

    /// Distance of the object's centre to `goal`, m.
    pub fn distance_to(&self, goal: &pb::Goal) -> f64 {
        let p = self.object_pose();
        (p[0] - goal.x).hypot(p[1] - goal.y)
    }

    /// What the robot measures now, numbered `seq`.
    pub fn observation(&self, seq: u64) -> pb::Observation {
        observation_of(&self.model, &self.state, self.time, seq)
    }

    /// Applies the velocity command `(v, ω)` for one period.
    pub fn step(&mut self, v: f64, omega: f64) {
        self.state = self
            .model
            .track_velocity(&self.state, v, omega, self.dt, self.substeps);
        self.time += self.dt;
    }
}

/// The observation of state `x` at `time`: robot pose and velocities,
/// object pose and world-frame twist.
pub fn observation_of(model: &Model, x: &State, time: f64, seq: u64) -> pb::Observation {
    let o = model.object_pose(x);
    let ov = model.object_velocity(x);
    pb::Observation {
        client_time: time,
        seq,
        robot: Some(pb::Pose2D {
            x: x[0],
            y: x[1],
            theta: x[2],
        }),
        v: x[3],
        omega: x[4],
        object: Some(pb::Pose2D {
            x: o[0],
            y: o[1],
            theta: o[2],
        }),
        object_twist: Some(pb::Twist2D {
            vx: ov[0],
            vy: ov[1],
            omega: ov[2],
        }),
    }
}

/// A goal `distance` m from the object's pose in `start`, at `bearing_deg`
/// (positive to the left) in the object's own frame.
pub fn relative_goal(model: &Model, start: &State, distance: f64, bearing_deg: f64) -> pb::Goal {
    let p = model.object_pose(start);
    let b = bearing_deg.to_radians() + p[2];
    pb::Goal {
        x: p[0] + distance * b.cos(),
        y: p[1] + distance * b.sin(),
        theta: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use freepush_model::{ObjectParams, RobotParams};

    fn model() -> Model {
        Model::new(RobotParams::default(), ObjectParams::default())
    }

    #[test]
    fn observation_matches_the_state() {
        let m = model();
        let mut plant = Plant::at_origin(m, 0.1);
        let o = plant.observation(0);
        let obj = o.object.unwrap();
        // Object centre is s = depth/2 + radius ahead of the robot.
        assert!((obj.x - (0.386 / 2.0 + 0.27)).abs() < 1e-12);
        assert_eq!(obj.y, 0.0);
        plant.step(0.2, 0.0);
        let o = plant.observation(1);
        assert_eq!(o.seq, 1);
        assert!((o.client_time - 0.1).abs() < 1e-12);
        assert!((o.v - 0.2).abs() < 1e-9, "v = {}", o.v);
        let tw = o.object_twist.unwrap();
        assert!(tw.vx > 0.1, "{tw:?}");
    }

    #[test]
    fn relative_goal_is_distance_away() {
        let m = model();
        let start = [0.0; NX];
        let g = relative_goal(&m, &start, 1.5, 30.0);
        let plant = Plant::at_origin(m, 0.1);
        assert!((plant.distance_to(&g) - 1.5).abs() < 1e-12);
        assert!(g.y > 0.0);
    }
}
