//! Closed-loop runs: the 10 Hz loop that drives a [`Controller`] from what a
//! [`Plant`] lets a robot observe, and the reference scenarios of the
//! paper's test setup.
//!
//! The controller sees only observations (poses, the robot's `(v, ω)`, the
//! object twist when the plant's sensing gives one); the state it plans
//! from is estimated from them exactly as the gRPC service does
//! ([`freepush_model::Model::estimate`]). Success is judged on the plant's
//! true object pose. A path scenario is reached when the true box is within
//! the tolerance of the path's end (and has made its way along the path),
//! and reports the true box's lateral error to the path at every step.

use std::sync::Arc;
use std::time::{Duration, Instant};

use freepush_config::path::{BoxPath, PathFinish, Shape};
use freepush_config::PathTracker;
use freepush_model::{ContactEstimate, Model, Observation, State};
use freepush_plant::Plant;

use crate::controller::{Controller, ControllerError, Miss, MissRule, StepOutput};

/// A closed-loop task: start state and object goal position, or a path
/// for the object (whose last waypoint is then the goal).
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: String,
    pub start: State,
    pub goal: [f64; 3],
    pub path: Option<Arc<BoxPath>>,
}

/// Desired box speed of the path scenarios, m/s.
pub const PATH_SPEED: f64 = freepush_config::path::DEFAULT_PATH_SPEED;

/// Radius of the tight paths' arcs, m ([`Scenario::tight_paths`]): the
/// tightest issue 30 asks paths to be followed round.
pub const TIGHT_RADIUS: f64 = 0.5;

/// Length of the straights before and after the tight paths' arcs, m.
pub const TIGHT_STRAIGHT: f64 = 0.3;

impl Scenario {
    /// A goal `distance` away from the object's start pose at `bearing_deg`
    /// (positive to the left) in the object's own frame; robot at the
    /// origin facing +x, contact offset `d`, φ = 0.
    pub fn relative(name: &str, model: &Model, d: f64, distance: f64, bearing_deg: f64) -> Self {
        let start: State = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, d, 0.0, 0.0];
        Self {
            name: name.to_string(),
            start,
            goal: freepush_plant::relative_goal(model, &start, distance, bearing_deg),
            path: None,
        }
    }

    /// A path scenario: robot at the origin facing +x, d = 0, φ = 0; the
    /// path starts at the box and is given by `points` from its start pose.
    pub fn along(
        name: &str,
        model: &Model,
        points: impl FnOnce([f64; 3]) -> Vec<[f64; 2]>,
    ) -> Self {
        let start: State = [0.0; freepush_model::NX];
        let path = BoxPath::new(
            points(model.object_pose(&start)),
            None,
            PATH_SPEED,
            PathFinish::Stop,
        )
        .expect("the reference shapes are valid paths");
        Self {
            name: name.to_string(),
            start,
            goal: path.end_goal(),
            path: Some(Arc::new(path)),
        }
    }

    /// A pose goal's bearing from the box's start heading, degrees (left
    /// positive); `None` for a path.
    pub fn bearing_deg(&self, model: &Model) -> Option<f64> {
        if self.path.is_some() {
            return None;
        }
        let p = model.object_pose(&self.start);
        let b = (self.goal[1] - p[1]).atan2(self.goal[0] - p[0]) - p[2];
        Some(freepush_model::contact::wrap_angle(b).to_degrees())
    }

    /// Distance the object has to go, m: the path's length, or the
    /// straight line from its start to the goal.
    pub fn distance(&self, model: &Model) -> f64 {
        if let Some(path) = &self.path {
            return path.length();
        }
        let p = model.object_pose(&self.start);
        (p[0] - self.goal[0]).hypot(p[1] - self.goal[1])
    }

    /// The path scenarios (paper Fig. 10): `s_curve` (two opposite arcs of
    /// radius 1 m, 3 m in all) and `quarter_circle` (radius 1.5 m), at
    /// [`PATH_SPEED`].
    pub fn paths(model: &Model) -> Vec<Scenario> {
        vec![
            Self::along("s_curve", model, |p| Shape::SCurve.points(p)),
            Self::along("quarter_circle", model, |p| Shape::QuarterCircle.points(p)),
        ]
    }

    /// Tight paths, run only when named (`bench --scenario tight_s`):
    /// `tight_s`, a slalom of three arcs of radius 0.5 m, left, right,
    /// left, 0.75 m each (the curvature changes sign every 0.75 m), and
    /// `tight_turn`, a quarter circle of radius 0.5 m, each between
    /// straights of 0.3 m, at [`PATH_SPEED`].
    pub fn tight_paths(model: &Model) -> Vec<Scenario> {
        let (k, arc) = (1.0 / TIGHT_RADIUS, 0.75);
        let quarter = TIGHT_RADIUS * std::f64::consts::FRAC_PI_2;
        let slalom = [
            (0.0, TIGHT_STRAIGHT),
            (k, arc),
            (-k, arc),
            (k, arc),
            (0.0, TIGHT_STRAIGHT),
        ];
        let turn = [(0.0, TIGHT_STRAIGHT), (k, quarter), (0.0, TIGHT_STRAIGHT)];
        vec![
            Self::along("tight_s", model, move |p| BoxPath::along_arcs(p, &slalom)),
            Self::along("tight_turn", model, move |p| BoxPath::along_arcs(p, &turn)),
        ]
    }

    /// The sideways goals of the paper's Fig. 6c (free against stable
    /// pushing): 0.6 m beside the box, to its left and to its right, from
    /// d = 0, φ = 0. With `straight_1.5m` (Fig. 6 straight ahead) and
    /// `offset_d0.25_straight_1.0m` (Fig. 7) they are the comparison's
    /// scenarios. Then `behind_1.5m`, a goal 1.5 m behind the box (behind
    /// the robot), which needs the box turned around.
    pub fn sideways(model: &Model) -> Vec<Scenario> {
        vec![
            Self::relative("sideways_0.6m_left", model, 0.0, 0.6, 90.0),
            Self::relative("sideways_0.6m_right", model, 0.0, 0.6, -90.0),
            Self::relative("behind_1.5m", model, 0.0, 1.5, 180.0),
        ]
    }

    /// Goals between the reference distances, run only when named (`bench
    /// --scenario left45_1.75m`): 1.75 m and 2.25 m, straight ahead and at
    /// ±30°, ±45° and ±60°. The box's lateral swing stands elsewhere when it
    /// comes to them than at 1.5 m and 2.0 m, so a setting chosen on the
    /// reference goals alone can pass them by luck (docs/decisions/contact-angle-weight.md).
    pub fn between(model: &Model) -> Vec<Scenario> {
        let mut all = Vec::new();
        for distance in [1.75, 2.25] {
            all.push(Self::relative(
                &format!("straight_{distance:.2}m"),
                model,
                0.0,
                distance,
                0.0,
            ));
            for bearing in [30.0, -30.0, 45.0, -45.0, 60.0, -60.0] {
                let side = if bearing > 0.0 { "left" } else { "right" };
                let name = format!("{side}{}_{distance:.2}m", f64::abs(bearing));
                all.push(Self::relative(&name, model, 0.0, distance, bearing));
            }
        }
        all
    }

    /// The reference scenarios: the five of issue 2 and bearings ±45° and
    /// ±60° at 1.5 m and 2.0 m (paper's test box and robot).
    pub fn reference(model: &Model) -> Vec<Scenario> {
        let mut all = vec![
            Self::relative("straight_1.5m", model, 0.0, 1.5, 0.0),
            Self::relative("left30_1.5m", model, 0.0, 1.5, 30.0),
            Self::relative("right30_1.5m", model, 0.0, 1.5, -30.0),
            Self::relative("left60_1.0m", model, 0.0, 1.0, 60.0),
            Self::relative("offset_d0.25_straight_1.0m", model, 0.25, 1.0, 0.0),
        ];
        for distance in [1.5, 2.0] {
            for bearing in [45.0, -45.0, 60.0, -60.0] {
                let side = if bearing > 0.0 { "left" } else { "right" };
                let name = format!("{side}{}_{distance:.1}m", f64::abs(bearing));
                all.push(Self::relative(&name, model, 0.0, distance, bearing));
            }
        }
        all
    }
}

/// Stop conditions of a closed-loop run.
#[derive(Debug, Clone, Copy)]
pub struct RunLimits {
    /// Object position error that counts as reached, m. Default 0.05.
    pub tolerance: f64,
    /// Simulated time limit, s. Default 40.
    pub time_limit: f64,
    /// What a pose goal's miss does (a session's `on_miss` and
    /// `max_reroute_travel`); a goal given up ends the run. Default theirs.
    pub miss: MissRule,
}

impl Default for RunLimits {
    fn default() -> Self {
        Self {
            tolerance: freepush_config::SessionSettings::default().goal_tolerance,
            time_limit: 40.0,
            miss: MissRule::default(),
        }
    }
}

/// One control period of a run: the true object pose, what the
/// controller was given and what it answered.
#[derive(Debug, Clone)]
pub struct StepRecord {
    pub time: f64,
    /// The state the controller planned from (estimated from the observation).
    pub state: State,
    /// The plant's true object pose.
    pub object: [f64; 3],
    pub output: StepOutput,
    /// Observation to command: estimation plus the controller's step.
    pub step_time: Duration,
    /// Path scenarios: the true box's distance to the path, m.
    pub lateral_error: Option<f64>,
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
    pub final_object: [f64; 3],
    pub steps: Vec<StepRecord>,
    /// The controller gave the goal up after a miss: why (the run ended
    /// there, the robot stopped).
    pub miss: Option<Miss>,
}

impl RunOutcome {
    /// Arc length travelled by the true box's centre over the run, m (the
    /// polyline through its position at every control period).
    pub fn box_travel(&self) -> f64 {
        let mut points = self
            .steps
            .iter()
            .map(|s| s.object)
            .chain(std::iter::once(self.final_object));
        let Some(mut last) = points.next() else {
            return 0.0;
        };
        let mut travel = 0.0;
        for p in points {
            travel += (p[0] - last[0]).hypot(p[1] - last[1]);
            last = p;
        }
        travel
    }

    /// Path scenarios: RMSE and maximum of the true box's lateral error
    /// over the steps of the run, m.
    pub fn lateral_error(&self) -> Option<(f64, f64)> {
        freepush_config::path::lateral_error_summary(
            self.steps.iter().filter_map(|s| s.lateral_error),
        )
    }
}

/// Runs `controller` against `plant` at the controller's sampling time
/// until the object is within `limits.tolerance` of the goal or the time
/// limit passes. `progress` sees every step and the error after it.
pub fn run(
    controller: &mut Controller,
    plant: &mut dyn Plant,
    scenario: &Scenario,
    limits: RunLimits,
    mut progress: impl FnMut(&StepRecord, f64),
) -> Result<RunOutcome, ControllerError> {
    let model = controller.config().model();
    controller.set_goal_tolerance(limits.tolerance)?;
    controller.set_miss_rule(limits.miss)?;
    controller.reset();
    if scenario.path.is_some() || controller.path().is_some() {
        controller.set_path(scenario.path.clone());
    }
    let error_of = |p: [f64; 3]| (p[0] - scenario.goal[0]).hypot(p[1] - scenario.goal[1]);
    // Path scenarios end at the path's end, judged on the true box; the
    // controller is told the progress of the box it is shown, as a
    // session's front tells it.
    let mut tracker = PathTracker::new();
    let mut observed = PathTracker::new();
    let mut done = |p: [f64; 3]| match &scenario.path {
        None => error_of(p) <= limits.tolerance,
        Some(path) => tracker.observe(path, [p[0], p[1]]).at_end(limits.tolerance),
    };
    let mut steps = Vec::new();
    let mut previous: Option<(Observation, ContactEstimate)> = None;
    let mut reached = done(plant.object_pose());
    let mut error = error_of(plant.object_pose());
    let mut miss = None;
    while !reached && miss.is_none() && plant.time() < limits.time_limit - 1e-9 {
        let obs = plant.observe();
        let started = Instant::now();
        let estimate = model.estimate(&obs, previous.as_ref().map(|(o, e)| (o, e)));
        let output = match &scenario.path {
            None => controller.step(&estimate.state, scenario.goal)?,
            Some(path) => {
                let status = observed.observe(path, Controller::path_box(&model, &estimate.state));
                controller.step_path(&estimate.state, status)?
            }
        };
        let step_time = started.elapsed();
        let object = plant.object_pose();
        let record = StepRecord {
            time: plant.time(),
            state: estimate.state,
            object,
            output,
            step_time,
            lateral_error: scenario
                .path
                .as_ref()
                .map(|p| p.nearest([object[0], object[1]]).distance),
        };
        plant.step(record.output.command.v, record.output.command.omega);
        miss = record.output.miss;
        previous = Some((obs, estimate));
        error = error_of(plant.object_pose());
        reached = done(plant.object_pose());
        progress(&record, error);
        steps.push(record);
    }
    Ok(RunOutcome {
        name: scenario.name.clone(),
        reached,
        final_error: error,
        sim_time: plant.time(),
        final_object: plant.object_pose(),
        steps,
        miss,
    })
}
