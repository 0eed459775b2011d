//! The model plant: the controller's own contact model integrated with RK4
//! substeps while the robot's velocity loop tracks each command over one
//! period ([`Model::track_velocity`]). Its parameters may differ from the
//! controller's, but its physics cannot: it is the optimistic case.

use freepush_model::{Model, Observation, State};

use crate::Plant;

/// RK4 substeps per control period of the model plant.
pub const SUBSTEPS: usize = 10;

/// The controller's model, integrated finely.
#[derive(Debug, Clone)]
pub struct ModelPlant {
    pub model: Model,
    pub state: State,
    dt: f64,
    time: f64,
}

impl ModelPlant {
    /// A plant starting at `state`, stepping `dt` per command.
    pub fn new(model: Model, state: State, dt: f64) -> Self {
        Self {
            model,
            state,
            dt,
            time: 0.0,
        }
    }
}

/// The observation of state `x` at `time`: robot pose and velocities,
/// object pose and world-frame twist.
pub fn observation_of(model: &Model, x: &State, time: f64) -> Observation {
    Observation {
        time,
        robot: [x[0], x[1], x[2]],
        v: x[3],
        omega: x[4],
        object: model.object_pose(x),
        object_twist: Some(model.object_velocity(x)),
    }
}

impl Plant for ModelPlant {
    fn step(&mut self, v: f64, omega: f64) {
        self.state = self
            .model
            .track_velocity(&self.state, v, omega, self.dt, SUBSTEPS);
        self.time += self.dt;
    }

    fn observe(&self) -> Observation {
        observation_of(&self.model, &self.state, self.time)
    }

    fn time(&self) -> f64 {
        self.time
    }

    fn dt(&self) -> f64 {
        self.dt
    }

    fn object_pose(&self) -> [f64; 3] {
        self.model.object_pose(&self.state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use freepush_model::{ObjectParams, RobotParams, NX};

    #[test]
    fn observation_matches_the_state_and_time_advances() {
        let m = Model::new(RobotParams::default(), ObjectParams::default());
        let mut plant = ModelPlant::new(m, [0.0; NX], 0.1);
        let o = plant.observe();
        // Object centre is s = depth/2 + radius ahead of the robot.
        assert!((o.object[0] - (0.386 / 2.0 + 0.27)).abs() < 1e-12);
        plant.step(0.2, 0.0);
        let o = plant.observe();
        assert!((o.time - 0.1).abs() < 1e-12);
        assert!((o.v - 0.2).abs() < 1e-9, "v = {}", o.v);
        assert!(o.object_twist.unwrap()[0] > 0.1);
    }
}
