//! The *goal* stage: what a step plans towards. A pose goal is planned
//! along a route by default ([`crate::config::MpcSettings::route_speed`]):
//! the first step for a goal draws an arc and a line from the box to it
//! ([`super::route::route`]), or a tighter turn for a goal inside
//! the turning circle and ahead of the box, and every step tracks it as a
//! path; once the box has come to the route's end beside the goal (or has
//! swung wide of a tight turn) the terminal cost alone finishes, and a box
//! that stalls there gets a new route from where it stopped, which loops
//! round to the goal (at most [`super::tuning::RouteTuning::max_reroutes`] times). A path
//! goal ([`super::Controller::set_path`]) is tracked as it is. The stall
//! judgement ([`Stall`]) is on what is observed, not on the plan.
//!
//! Such a stall is a *miss*. What it does is the session's
//! ([`MissRule`]): a new route while the new routes' length stays within
//! `max_reroute_travel`, or a stop where the box is; a goal given up
//! ([`Miss`]) stops the robot until the goal changes.

use std::collections::VecDeque;
use std::sync::Arc;

use freepush_config::{BoxPath, OnMiss, PathFinish, PathStatus, PathTracker, SessionSettings};
use freepush_model::state::ix;
use freepush_model::State;

use super::finish;
use super::output::Miss;
use super::tuning::{ControllerTuning, StallTuning};
use crate::config::Config;

/// What one step plans towards.
#[derive(Debug, Clone)]
pub(super) enum Target {
    /// The pose goal under the terminal cost; the box `distance` from it.
    Terminal { goal: [f64; 3], distance: f64 },
    /// Along a path or a route, the box at `status` on it.
    Track(Tracking),
}

/// What a pose-goal step does: plan towards a target, or stop without a
/// solve, the goal given up after a miss.
#[derive(Debug, Clone)]
pub(super) enum PoseStep {
    Plan(Target),
    GivenUp(Miss),
}

/// What a pose goal's miss does: the session's `on_miss` and
/// `max_reroute_travel` ([`SessionSettings`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissRule {
    pub on_miss: OnMiss,
    /// The length of the new routes one goal may be given, m.
    pub max_reroute_travel: f64,
}

impl Default for MissRule {
    fn default() -> Self {
        let s = SessionSettings::default();
        Self {
            on_miss: s.on_miss,
            max_reroute_travel: s.max_reroute_travel,
        }
    }
}

/// A tracking step's path and where the box is on it.
#[derive(Debug, Clone)]
pub(super) struct Tracking {
    pub path: Arc<BoxPath>,
    pub status: PathStatus,
    /// Weight of the error across the path (`mpc.path_weight` or
    /// `mpc.route_weight`).
    pub weight: f64,
    /// A route's pose goal and how it finishes this step; `None` for a path.
    pub route: Option<RouteGoal>,
    /// Whether this step gave the goal a new route after a stall.
    pub rerouted: bool,
}

impl Tracking {
    /// What is left of the path, which stalling is judged on (not the
    /// distance to a reference that moves with the box).
    pub fn left(&self) -> f64 {
        self.status.remaining + self.status.lateral_error
    }
}

/// The goal of a route step, the length of the route's approach this step
/// ([`finish::approach`]), and whether the box is brought in slowly
/// ([`finish::slow`]).
#[derive(Debug, Clone, Copy)]
pub(super) struct RouteGoal {
    pub goal: [f64; 3],
    pub approach: f64,
    pub slow: bool,
}

/// How a pose goal is planned when routes are on.
#[derive(Debug, Clone)]
enum Route {
    /// Not yet decided: the next step draws a route.
    Unplanned,
    /// Along this route, the box at the tracker's progress; `tight` for a
    /// tight turn to a goal inside the turning circle.
    Following {
        path: Arc<BoxPath>,
        tracker: PathTracker,
        tight: bool,
        /// The box was not calm near the route's end ([`finish::approach`]):
        /// the route keeps its approach.
        swung: bool,
    },
    /// With the terminal cost alone: the goal was inside the route's
    /// turning circle, ahead of the box and closer than the robot turns at
    /// the route's speed, or the box came to the end of its route beside
    /// the goal. Decided once per goal, so the problem is not switched back
    /// and forth.
    Terminal,
    /// Given up after a miss: the robot stops until the goal changes.
    Missed(Miss),
}

/// The goal a controller is given and its progress: the path of path
/// steps, and the route of the last pose goal.
#[derive(Debug)]
pub(super) struct Goals {
    /// The path of path steps (the box's progress on it is the caller's:
    /// [`super::Controller::step_path`]).
    path: Option<Arc<BoxPath>>,
    /// The pose goal of the last route step.
    route_goal: Option<[f64; 3]>,
    route: Route,
    /// New routes given to `route_goal` after a stall.
    reroutes: u32,
    /// Their length in all, m.
    reroute_travel: f64,
}

impl Goals {
    pub(super) fn new() -> Self {
        Self {
            path: None,
            route_goal: None,
            route: Route::Unplanned,
            reroutes: 0,
            reroute_travel: 0.0,
        }
    }

    /// The pose goal of the last route step, if any.
    #[cfg(test)]
    pub(super) fn route_goal(&self) -> Option<[f64; 3]> {
        self.route_goal
    }

    /// New routes the routed pose goal has been given after misses, and
    /// their length in all, m.
    pub(super) fn reroutes(&self) -> (u32, f64) {
        (self.reroutes, self.reroute_travel)
    }

    pub(super) fn set_path(&mut self, path: Option<Arc<BoxPath>>) {
        self.path = path;
    }

    pub(super) fn path(&self) -> Option<&Arc<BoxPath>> {
        self.path.as_ref()
    }

    /// Forgets the route of the pose goal.
    pub(super) fn forget_route(&mut self) {
        self.route_goal = None;
        self.route = Route::Unplanned;
        self.reroutes = 0;
        self.reroute_travel = 0.0;
    }

    /// A path step's target: the box at `status` on the path; `None`
    /// without a path.
    pub(super) fn path_target(&self, config: &Config, status: PathStatus) -> Option<Tracking> {
        let path = self.path.as_ref()?;
        Some(Tracking {
            path: path.clone(),
            status,
            weight: config.mpc.path_weight,
            route: None,
            rerouted: false,
        })
    }

    /// Records `goal` as the routed pose goal; whether it moved from the
    /// last one by more than `tuning.solve.goal_change` (then its route is
    /// forgotten, and so must the plan be).
    pub(super) fn route_goal_moved(&mut self, goal: [f64; 3], tuning: &ControllerTuning) -> bool {
        let moved = self
            .route_goal
            .replace(goal)
            .is_some_and(|g| (g[0] - goal[0]).hypot(g[1] - goal[1]) > tuning.solve.goal_change);
        if moved {
            self.route = Route::Unplanned;
            self.reroutes = 0;
            self.reroute_travel = 0.0;
        }
        moved
    }

    /// A routed pose goal's target from `state` (the box at `object`), the
    /// box `stalled` so far: the route, the terminal cost, or a stop after a
    /// miss. A reroute (`Tracking::rerouted`) needs the plan forgotten.
    pub(super) fn route_target(
        &mut self,
        state: &State,
        object: [f64; 3],
        goal: [f64; 3],
        stalled: bool,
        context: &RouteContext,
    ) -> PoseStep {
        let RouteContext {
            config,
            tuning,
            goal_tolerance,
            miss,
        } = *context;
        let mut rerouted = false;
        if matches!(self.route, Route::Unplanned) {
            self.route = plan_route(config, tuning, state, object, goal);
        } else if matches!(self.route, Route::Terminal) && stalled {
            // A miss: the box stalled under the terminal cost (it passed
            // beside the goal and ran on, or the terminal cost parks it).
            match miss.on_miss {
                OnMiss::Stop => self.route = Route::Missed(Miss::Stopped),
                OnMiss::Reroute if self.reroutes >= tuning.route.max_reroutes => {
                    self.route = Route::Missed(Miss::ReroutesExhausted);
                }
                OnMiss::Reroute => {
                    // A new route from where the box is loops round to the
                    // goal, if its length fits. The count holds also when
                    // none is drawn, so the check is not made every step.
                    let route = plan_route(config, tuning, state, object, goal);
                    match &route {
                        Route::Following { path, .. }
                            if self.reroute_travel + path.length() > miss.max_reroute_travel =>
                        {
                            self.route = Route::Missed(Miss::TravelLimit);
                        }
                        Route::Following { path, .. } => {
                            self.reroutes += 1;
                            self.reroute_travel += path.length();
                            rerouted = true;
                            self.route = route;
                        }
                        _ => self.reroutes += 1,
                    }
                }
            }
        }
        if let Route::Missed(miss) = self.route {
            return PoseStep::GivenUp(miss);
        }
        let terminal = Target::Terminal {
            goal,
            distance: (goal[0] - object[0]).hypot(goal[1] - object[1]),
        };
        let Route::Following {
            path,
            tracker,
            tight,
            swung,
        } = &mut self.route
        else {
            return PoseStep::Plan(terminal);
        };
        let status = tracker.observe(path, [object[0], object[1]]);
        if finish::route_ended(status, *tight, &tuning.route, &tuning.tight_turn) {
            // The box has come to the end of the route without reaching the
            // goal (it passed beside it), or has swung wide of a tight turn:
            // the terminal cost finishes.
            self.route = Route::Terminal;
            return PoseStep::Plan(terminal);
        }
        let (approach, calm) = finish::approach(
            config.mpc.route_approach_length,
            status,
            state[ix::PHI],
            *swung,
            &tuning.calm,
        );
        *swung = !calm;
        PoseStep::Plan(Target::Track(Tracking {
            path: path.clone(),
            status,
            weight: config.mpc.route_weight,
            route: Some(RouteGoal {
                goal,
                approach,
                slow: finish::slow(status, goal_tolerance, &tuning.slow_finish),
            }),
            rerouted,
        }))
    }
}

/// What a route step needs to know besides the goal and the state.
#[derive(Debug, Clone, Copy)]
pub(super) struct RouteContext<'a> {
    pub config: &'a Config,
    pub tuning: &'a ControllerTuning,
    pub goal_tolerance: f64,
    pub miss: MissRule,
}

/// How a pose goal is planned from `state` (the box at `object`): a route
/// from where the box is along the robot's heading (the direction it
/// pushes), or the terminal cost.
fn plan_route(
    config: &Config,
    tuning: &ControllerTuning,
    state: &State,
    object: [f64; 3],
    goal: [f64; 3],
) -> Route {
    let start = [object[0], object[1], state[ix::THETA]];
    let radius = config.mpc.route_radius;
    let speed = config.mpc.route_speed;
    let target = [goal[0], goal[1]];
    let bearing = freepush_model::contact::wrap_angle(
        (goal[1] - start[1]).atan2(goal[0] - start[0]) - start[2],
    );
    // A goal inside the turning circle but ahead of the box gets a tighter
    // turn, a little tighter than the arc that ends on it so that the route
    // ends straight, followed slower where the robot could not turn it at
    // the route's speed; one beside or behind it gets a route that goes
    // straight on first (docs/decisions/routes.md).
    let t = &tuning.tight_turn;
    let tight = t.enabled
        && super::route::inside_turn(start, target, radius)
        && bearing.abs() < super::tuning::radians(t.lead_in_bearing_deg);
    let (radius, speed) = if tight {
        let distance = (target[0] - start[0]).hypot(target[1] - start[1]);
        let tight = t.radius_fraction * distance / (2.0 * bearing.abs().sin().max(1e-9));
        // Slower on a turn the robot could not follow at the route's
        // speed; the terminal cost if that is much slower.
        let turnable = t.speed_fraction * tight * config.robot.omega_max;
        let slowed = speed.min(turnable);
        (
            (slowed >= t.min_speed_fraction * speed).then_some(tight),
            slowed,
        )
    } else {
        (Some(radius), speed)
    };
    radius
        .and_then(|r| super::route::route(start, target, r, tuning.route.lead_in_margin))
        .and_then(|points| BoxPath::new(points, None, speed, PathFinish::Stop).ok())
        .map_or(Route::Terminal, |path| Route::Following {
            path: Arc::new(path),
            tracker: PathTracker::new(),
            tight,
            swung: false,
        })
}

/// The observed distances to the goal over the last steps
/// ([`StallTuning`]).
#[derive(Debug, Default)]
pub(super) struct Stall {
    history: VecDeque<f64>,
    /// What the last [`Stall::observe`] returned.
    stalled: bool,
}

impl Stall {
    pub(super) fn reset(&mut self) {
        self.history.clear();
        self.stalled = false;
    }

    /// What the last observation judged.
    pub(super) fn stalled(&self) -> bool {
        self.stalled
    }

    /// Records the observed distance to the goal; returns whether the box
    /// is stalled short of it.
    pub(super) fn observe(&mut self, distance: f64, tuning: &StallTuning) -> bool {
        if distance <= tuning.distance {
            self.reset();
            return false;
        }
        self.history.push_back(distance);
        if self.history.len() <= tuning.steps {
            return false;
        }
        let before = self.history.pop_front().expect("more than `steps` entries");
        self.stalled = before - distance < tuning.motion;
        self.stalled
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_that_comes_no_closer_for_a_second_is_stalled() {
        let tuning = StallTuning::default();
        let mut p = Stall::default();
        // Closing in at 2 cm per step: never stalled.
        assert!((0..30).all(|k| !p.observe(1.0 - 0.02 * k as f64, &tuning)));
        // Standing 5 cm short: stalled once a full window has passed.
        let stalled: Vec<bool> = (0..12).map(|_| p.observe(0.05, &tuning)).collect();
        assert!(
            !stalled[..tuning.steps - 5].iter().any(|s| *s),
            "{stalled:?}"
        );
        assert!(stalled[tuning.steps..].iter().all(|s| *s), "{stalled:?}");
        // Within `distance` of the goal it is arrival, not a stall.
        assert!((0..20).all(|_| !p.observe(0.01, &tuning)));
    }

    fn route_of(config: &Config, tuning: &ControllerTuning, goal: [f64; 2]) -> Route {
        let state = [0.0; freepush_model::NX];
        let object = config.model().object_pose(&state);
        let goal = [object[0] + goal[0], object[1] + goal[1], 0.0];
        plan_route(config, tuning, &state, object, goal)
    }

    #[test]
    fn a_goal_inside_the_turn_and_ahead_gets_a_tight_turn_unless_that_is_off() {
        let config = Config::default();
        let (s, c) = 60f64.to_radians().sin_cos();
        let goal = [c, s];
        let tuning = ControllerTuning::default();
        let Route::Following { tight, path, .. } = route_of(&config, &tuning, goal) else {
            panic!("a route");
        };
        assert!(tight);
        // Tighter than the default radius, hence slower than the route's speed.
        assert!(path.speed() <= config.mpc.route_speed);
        let mut off = tuning;
        off.tight_turn.enabled = false;
        let Route::Following { tight, path, .. } = route_of(&config, &off, goal) else {
            panic!("a route with a lead-in");
        };
        assert!(!tight);
        assert_eq!(path.speed(), config.mpc.route_speed);
        // Straight ahead: an ordinary route.
        let Route::Following { tight, .. } = route_of(&config, &tuning, [1.5, 0.0]) else {
            panic!("a route");
        };
        assert!(!tight);
    }

    /// A goal 1.5 m ahead and 0.5 m to the left, its route ended beside
    /// it (the terminal cost), at most one new route.
    fn missed() -> (Config, ControllerTuning, State, [f64; 3], [f64; 3], Goals) {
        let config = Config::default();
        let mut tuning = ControllerTuning::default();
        tuning.route.max_reroutes = 1;
        let state = [0.0; freepush_model::NX];
        let object = config.model().object_pose(&state);
        let goal = [object[0] + 1.5, object[1] + 0.5, 0.0];
        let mut g = Goals::new();
        g.route_goal_moved(goal, &tuning);
        g.route = Route::Terminal;
        (config, tuning, state, object, goal, g)
    }

    #[test]
    fn a_stalled_terminal_goal_is_rerouted_at_most_max_reroutes_times_then_given_up() {
        let rule = MissRule::default();
        let (config, tuning, state, object, goal, mut g) = missed();
        let context = RouteContext {
            config: &config,
            tuning: &tuning,
            goal_tolerance: 0.05,
            miss: rule,
        };
        // Not stalled: the terminal cost stays.
        let t = g.route_target(&state, object, goal, false, &context);
        assert!(matches!(t, PoseStep::Plan(Target::Terminal { .. })));
        // Stalled: one new route, its length counted.
        let t = g.route_target(&state, object, goal, true, &context);
        let PoseStep::Plan(Target::Track(Tracking {
            rerouted: true,
            path,
            ..
        })) = t
        else {
            panic!("a new route, got {t:?}");
        };
        assert_eq!(g.reroutes(), (1, path.length()));
        assert!(path.length() > 1.5 && path.length() < rule.max_reroute_travel);
        // Stalled again: no more routes; the goal is given up and stays so.
        g.route = Route::Terminal;
        for stalled in [true, false] {
            let t = g.route_target(&state, object, goal, stalled, &context);
            assert!(
                matches!(t, PoseStep::GivenUp(Miss::ReroutesExhausted)),
                "{t:?}"
            );
        }
        // A moved goal starts again.
        assert!(g.route_goal_moved([goal[0] + 0.5, goal[1], 0.0], &tuning));
        assert_eq!(g.reroutes(), (0, 0.0));
        let t = g.route_target(&state, object, goal, false, &context);
        assert!(matches!(t, PoseStep::Plan(Target::Track(_))), "{t:?}");
    }

    #[test]
    fn a_miss_stops_when_the_session_says_so_or_its_route_would_be_too_long() {
        let stop = MissRule {
            on_miss: OnMiss::Stop,
            ..MissRule::default()
        };
        let short = MissRule {
            max_reroute_travel: 1.0,
            ..MissRule::default()
        };
        for (rule, expected) in [(stop, Miss::Stopped), (short, Miss::TravelLimit)] {
            let (config, tuning, state, object, goal, mut g) = missed();
            let context = RouteContext {
                config: &config,
                tuning: &tuning,
                goal_tolerance: 0.05,
                miss: rule,
            };
            let t = g.route_target(&state, object, goal, false, &context);
            assert!(
                matches!(t, PoseStep::Plan(Target::Terminal { .. })),
                "{t:?}"
            );
            let t = g.route_target(&state, object, goal, true, &context);
            assert!(
                matches!(t, PoseStep::GivenUp(miss) if miss == expected),
                "{rule:?}: {t:?}"
            );
            assert_eq!(g.reroutes(), (0, 0.0), "no route was given");
        }
    }
}
