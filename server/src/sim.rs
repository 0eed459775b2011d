//! Closed-loop simulation: a plant that integrates the model finely (its
//! parameters may differ from the controller's), the 10 Hz loop that runs
//! a [`Controller`] against it, and the reference scenarios of the paper's
//! test setup.

use freepush_model::{Model, State};

use crate::controller::{Command, Controller, ControllerError, StepOutput};

/// The simulated world: integrates the plant model with RK4 substeps while
/// the robot's velocity loop tracks each command over one period.
#[derive(Debug, Clone)]
pub struct Plant {
    pub model: Model,
    /// RK4 substeps per control period. Default 10.
    pub substeps: usize,
}

impl Plant {
    pub fn new(model: Model) -> Self {
        Self {
            model,
            substeps: 10,
        }
    }

    /// Advances `dt` under a velocity command: the robot's velocity
    /// controller applies the constant accelerations that reach the
    /// commanded `(v, ω)` at the end of the period (MODEL.md section 5).
    pub fn step(&self, x: &State, cmd: Command, dt: f64) -> State {
        self.model
            .track_velocity(x, cmd.v, cmd.omega, dt, self.substeps)
    }
}

/// A closed-loop task: start state and object goal position.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: String,
    pub start: State,
    pub goal: [f64; 3],
}

impl Scenario {
    /// A goal `distance` away from the object's start pose at `bearing_deg`
    /// (positive to the left) in the object's own frame; robot at the
    /// origin facing +x, contact offset `d`, φ = 0.
    pub fn relative(name: &str, model: &Model, d: f64, distance: f64, bearing_deg: f64) -> Self {
        let start: State = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, d, 0.0, 0.0];
        let p = model.object_pose(&start);
        let b = bearing_deg.to_radians() + p[2];
        Self {
            name: name.to_string(),
            start,
            goal: [p[0] + distance * b.cos(), p[1] + distance * b.sin(), 0.0],
        }
    }

    /// The reference scenarios (issue 2; paper's test box and robot).
    pub fn reference(model: &Model) -> Vec<Scenario> {
        vec![
            Self::relative("straight_1.5m", model, 0.0, 1.5, 0.0),
            Self::relative("left30_1.5m", model, 0.0, 1.5, 30.0),
            Self::relative("right30_1.5m", model, 0.0, 1.5, -30.0),
            Self::relative("left60_1.0m", model, 0.0, 1.0, 60.0),
            Self::relative("offset_d0.25_straight_1.0m", model, 0.25, 1.0, 0.0),
        ]
    }
}

/// Stop conditions of a closed-loop run.
#[derive(Debug, Clone, Copy)]
pub struct RunLimits {
    /// Object position error that counts as reached, m. Default 0.05.
    pub tolerance: f64,
    /// Simulated time limit, s. Default 40.
    pub time_limit: f64,
}

impl Default for RunLimits {
    fn default() -> Self {
        Self {
            tolerance: 0.05,
            time_limit: 40.0,
        }
    }
}

/// One control period of a run: the plant's state and what the
/// controller answered.
#[derive(Debug, Clone)]
pub struct StepRecord {
    pub time: f64,
    pub state: State,
    pub object: [f64; 3],
    pub output: StepOutput,
}

impl StepRecord {
    /// The planned push force of the first interval, N (NaN without a plan).
    pub fn push_force(&self) -> f64 {
        self.output
            .plan
            .push_force
            .first()
            .copied()
            .unwrap_or(f64::NAN)
    }
}

/// The result of a closed-loop run.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    pub name: String,
    pub reached: bool,
    pub final_error: f64,
    pub sim_time: f64,
    pub final_state: State,
    pub steps: Vec<StepRecord>,
}

/// Runs `controller` against `plant` at the controller's sampling time
/// until the object is within `limits.tolerance` of the goal or the time
/// limit passes. `progress` sees every step.
pub fn run(
    controller: &mut Controller,
    plant: &Plant,
    scenario: &Scenario,
    limits: RunLimits,
    mut progress: impl FnMut(&StepRecord, f64),
) -> Result<RunOutcome, ControllerError> {
    let dt = controller.config().mpc.dt;
    controller.reset();
    let mut x = scenario.start;
    let mut t = 0.0;
    let mut steps = Vec::new();
    let error_of = |x: &State| {
        let p = plant.model.object_pose(x);
        (p[0] - scenario.goal[0]).hypot(p[1] - scenario.goal[1])
    };
    let mut error = error_of(&x);
    let mut x_next;
    while error > limits.tolerance && t < limits.time_limit - 1e-9 {
        let out = controller.step(&x, scenario.goal)?;
        x_next = plant.step(&x, out.command, dt);
        let record = StepRecord {
            time: t,
            state: x,
            object: plant.model.object_pose(&x),
            output: out,
        };
        x = x_next;
        t += dt;
        error = error_of(&x);
        progress(&record, error);
        steps.push(record);
    }
    Ok(RunOutcome {
        name: scenario.name.clone(),
        reached: error <= limits.tolerance,
        final_error: error,
        sim_time: t,
        final_state: x,
        steps,
    })
}
