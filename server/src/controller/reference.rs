//! The *reference* stage: a pure function from a tracking step's path, the
//! box's place on it and the tuning to the per-stage references and
//! weights the tracking OCP takes ([`crate::ocp::Reference`]), and its
//! terminal goal. No solver inside: testable on its own.
//!
//! The reference of interval k is the point `k δt · speed` further along
//! the path than the box's progress (after the actuation delay), never
//! behind the box, so a box that lags is pulled on rather than towards a
//! point it has passed; the error along the path weighs less than the
//! error across it (`mpc.path_lag_fraction`), so a box that lags is pulled
//! back onto the path, not along a chord. Past the end of a path that
//! stops there the references run on in its last direction, so the box
//! passes through the end (where the session stops) rather than stalling
//! beside it; a path that holds its end puts them on the end with zero
//! weight, so once the horizon reaches past it the problem is the pose
//! goal's terminal cost on the last waypoint. A route's reference runs at
//! its own speed on its turn and over its approach and at the cruise speed
//! on the straight between ([`SpeedProfile`]), with heavier weights over
//! its last metres (`mpc.route_finish_length`).

use freepush_config::{BoxPath, PathFinish};

use super::goal::Tracking;
use super::tuning::{ControllerTuning, StraightTuning};
use crate::config::Config;
use crate::ocp::Reference;

/// What a tracking solve is given: a reference per planned state
/// `xᵏ`, k = 1..=N (index k-1), and the terminal goal.
#[derive(Debug, Clone, PartialEq)]
pub struct References {
    pub stages: Vec<Reference>,
    pub goal: [f64; 3],
}

/// The references of a tracking step along `t.path`, the plan starting
/// `delay` periods after the measured box.
pub(super) fn references(
    t: &Tracking,
    config: &Config,
    tuning: &ControllerTuning,
    delay: usize,
) -> References {
    let path = &*t.path;
    let weight = t.weight;
    let (n, dt) = (config.mpc.horizon, config.mpc.dt);
    let lag_weight = weight * config.mpc.path_lag_fraction;
    let run_through = path.finish() == PathFinish::Stop;
    let end = path.end_goal();
    let length = path.length();
    let contact_weight = config.mpc.contact_angle_weight;
    let lever = config.push_lever();
    // With a weight in bends
    // ([`super::tuning::PathTuning::bend_contact_weight`], 0 by default),
    // a path's φ is damped about the angle its curvature needs; a route's
    // only on its straights, about 0.
    let bend_contact_weight = match t.route {
        Some(_) => 0.0,
        None => tuning.path.bend_contact_weight,
    };
    let corner_spread = (config.object.depth.powi(2) + config.object.width.powi(2)) / 4.0;
    let d_max = config.d_max();
    let angle_at = |s: f64| -> f64 {
        if bend_contact_weight > 0.0 {
            contact_angle(path.curvature_at(s, lever), lever, corner_spread, d_max)
        } else {
            0.0
        }
    };
    // The reference at arc length s, `straight` there: on the path, or
    // past its end.
    let reference = |s: f64, straight: bool| -> Reference {
        if s <= length {
            Reference {
                point: path.point_at(s),
                heading: path.heading_at(s),
                lateral_weight: weight,
                lag_weight,
                contact_weight: if straight {
                    contact_weight
                } else {
                    bend_contact_weight
                },
                contact_angle: angle_at(s),
            }
        } else if run_through {
            let (sin, cos) = end[2].sin_cos();
            Reference {
                point: [end[0] + (s - length) * cos, end[1] + (s - length) * sin],
                heading: end[2],
                lateral_weight: weight,
                lag_weight,
                contact_weight,
                contact_angle: 0.0,
            }
        } else {
            Reference {
                point: [end[0], end[1]],
                heading: end[2],
                lateral_weight: 0.0,
                lag_weight: 0.0,
                contact_weight,
                contact_angle: 0.0,
            }
        }
    };
    // A route's finish: heavier weights over its last metres, so the box
    // closes its lateral offset before it passes the goal.
    let finish_from = match t.route {
        Some(_) if config.mpc.route_finish_length > 0.0 => length - config.mpc.route_finish_length,
        _ => f64::INFINITY,
    };
    let finish_factor = config.mpc.route_finish_factor;
    // A route runs at its cruise speed on the straight; a path at its own
    // speed throughout.
    let profile = match t.route {
        Some(r) => {
            let profile = SpeedProfile::route(path, config.route_cruise_speed(), r.approach);
            if r.slow {
                profile.at_most(tuning.slow_finish.speed)
            } else {
                profile
            }
        }
        None => SpeedProfile::constant(path),
    };
    // Whether the path is straight is judged once per reference: its
    // contact weight and the speed on to the next one both need it.
    let straight_at = |s: f64| straight_at(path, s, &tuning.straight);
    let mut s = t.status.progress;
    let mut straight = straight_at(s);
    // A path's reference slows where it bends more than the robot turns
    // at its speed ([`super::tuning::PathTuning::bend_turn_rate_fraction`]).
    let fraction = tuning.path.bend_turn_rate_fraction;
    let turnable = fraction * config.robot.omega_max;
    let bend_limit = |s: f64| -> f64 {
        if t.route.is_some() || fraction == 0.0 {
            return f64::INFINITY;
        }
        turnable / path.curvature_at(s, lever).abs()
    };
    let mut advance = || {
        s += profile.speed_at(s, straight).min(bend_limit(s)) * dt;
        straight = straight_at(s);
        (s, straight)
    };
    // The plan starts `delay` periods after the measured box.
    for _ in 0..delay {
        advance();
    }
    let stages: Vec<Reference> = (0..n)
        .map(|_| {
            let (s, straight) = advance();
            let mut r = reference(s, straight);
            if s > finish_from {
                r.lateral_weight *= finish_factor;
                r.lag_weight *= finish_factor;
            }
            r
        })
        .collect();
    // The terminal goal: the last reference, or the end of a path that
    // holds it once the horizon reaches past it.
    let s_end = s;
    let last = stages[n - 1];
    let goal = if s_end <= length || run_through {
        [last.point[0], last.point[1], last.heading]
    } else {
        end
    };
    References { stages, goal }
}

/// The contact angle φ = θ_o − θ_r (docs/model.md section 1) of a steady
/// push of the controller's model round a bend of `curvature` (1/m, left
/// positive), rad: the box centre on the bend, its heading along it, the
/// robot centre `lever` behind it and offset d along the face.
///
/// Robot and box turn together about the bend's centre c. At the speeds
/// of a bend the model's floor friction is nearly linear in each corner's
/// velocity (`tanh(k v / 2)`, k v / 2 ≈ 0.1–0.2; docs/model.md section 3),
/// so the box moving at v and turning at ω = v κ meets a force −4 c v and
/// a moment −c ω Σ|c_i|² = −4 c ω ρ², ρ² = `corner_spread` (the corners'
/// mean squared distance from the centre, (depth² + width²) / 4). The
/// push F along the face normal at offset d balances both: F = 4 c v and
/// d = −κ ρ², within `d_max`. In the box frame the robot centre is then at
/// (−L, d) and c at (0, 1/κ); it moves along ẑ × (robot − c) ∝
/// (1/κ − d, −L), and a differential drive moves along its heading, so
/// φ = atan(L κ / (1 − d κ)): to the left (φ > 0) in a left bend, and
/// less than the d = 0 angle atan(L κ) because the contact slides to the
/// bend's outside to turn the box.
pub(super) fn contact_angle(curvature: f64, lever: f64, corner_spread: f64, d_max: f64) -> f64 {
    let d = (-curvature * corner_spread).clamp(-d_max, d_max);
    (lever * curvature / (1.0 - d * curvature)).atan()
}

/// How fast a tracking step's reference moves along its path.
#[derive(Debug, Clone, Copy)]
pub(super) struct SpeedProfile {
    /// The path's own speed, m/s.
    speed: f64,
    /// Speed on the straight parts before `approach_from`, m/s.
    cruise: f64,
    /// Arc length from which the path's own speed holds again, m.
    approach_from: f64,
}

impl SpeedProfile {
    /// The path's speed throughout.
    pub(super) fn constant(path: &BoxPath) -> Self {
        Self {
            speed: path.speed(),
            cruise: path.speed(),
            approach_from: f64::NEG_INFINITY,
        }
    }

    /// A route's (`mpc.route_cruise_speed`): `cruise` on the straight parts
    /// up to `approach` before the end, the route's own speed on its turns
    /// (where the robot's turn rate bounds how fast the box can follow)
    /// and over the approach (where the box's lateral swing must die down
    /// before the goal).
    pub(super) fn route(path: &BoxPath, cruise: f64, approach: f64) -> Self {
        Self {
            speed: path.speed(),
            cruise,
            approach_from: path.length() - approach,
        }
    }

    /// The same, no faster than `limit` anywhere.
    fn at_most(self, limit: f64) -> Self {
        Self {
            speed: self.speed.min(limit),
            cruise: self.cruise.min(limit),
            ..self
        }
    }

    /// The reference's speed at arc length `s`, where the path is
    /// `straight` or not ([`straight_at`]).
    pub(super) fn speed_at(&self, s: f64, straight: bool) -> f64 {
        if straight && s < self.approach_from {
            self.cruise
        } else {
            self.speed
        }
    }
}

/// Whether `path` is straight at arc length `s` ([`StraightTuning`]).
pub(super) fn straight_at(path: &BoxPath, s: f64, tuning: &StraightTuning) -> bool {
    let turn = freepush_model::contact::wrap_angle(
        path.heading_at(s + tuning.span) - path.heading_at(s - tuning.span),
    );
    turn.abs() < tuning.turn
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use freepush_config::PathStatus;

    use super::*;
    use crate::controller::goal::RouteGoal;

    /// A route step from the start of a route to `goal` (from the origin,
    /// facing +x), the box on it, with the default approach.
    fn route_step(config: &Config, goal: [f64; 2]) -> Tracking {
        let points = crate::controller::route::route([0.0; 3], goal, config.mpc.route_radius, 1.0)
            .expect("a route");
        let path = BoxPath::new(points, None, config.mpc.route_speed, PathFinish::Stop).unwrap();
        let status = PathStatus {
            progress: 0.0,
            remaining: path.length(),
            lateral_error: 0.0,
            end_distance: path.length(),
        };
        Tracking {
            path: Arc::new(path),
            status,
            weight: config.mpc.route_weight,
            route: Some(RouteGoal {
                goal: [goal[0], goal[1], 0.0],
                approach: config.mpc.route_approach_length,
                slow: false,
            }),
            rerouted: false,
        }
    }

    fn spacing(r: &References) -> Vec<f64> {
        r.stages
            .windows(2)
            .map(|w| (w[1].point[0] - w[0].point[0]).hypot(w[1].point[1] - w[0].point[1]))
            .collect()
    }

    #[test]
    fn a_straight_route_spaces_its_references_at_the_cruise_speed_and_slows_when_asked() {
        // 2 m straight ahead from rest: the horizon's 5 s at 0.3 m/s reach
        // 1.5 m, short of the approach's last 0.5 m.
        let config = Config::default();
        let tuning = ControllerTuning::default();
        let step = route_step(&config, [2.0, 0.0]);
        let r = references(&step, &config, &tuning, 0);
        assert_eq!(r.stages.len(), config.mpc.horizon);
        assert!(spacing(&r).iter().all(|&d| (d - 0.03).abs() < 1e-9));
        assert!(r
            .stages
            .iter()
            .all(|s| s.lateral_weight == config.mpc.route_weight));
        // The terminal goal is the last reference.
        let last = r.stages.last().unwrap();
        assert_eq!(r.goal, [last.point[0], last.point[1], last.heading]);
        // A delay moves every reference on by its periods.
        let delayed = references(&step, &config, &tuning, 2);
        assert!((delayed.stages[0].point[0] - r.stages[2].point[0]).abs() < 1e-9);
        // The slow finish caps the speed everywhere.
        let mut slow = step.clone();
        slow.route = slow.route.map(|g| RouteGoal { slow: true, ..g });
        let s = references(&slow, &config, &tuning, 0);
        let cap = tuning.slow_finish.speed * config.mpc.dt;
        assert!(spacing(&s).iter().all(|&d| (d - cap).abs() < 1e-9));
    }

    #[test]
    fn the_contact_weight_is_set_where_a_route_is_straight_and_only_there() {
        let mut config = Config::default();
        config.mpc.contact_angle_weight = 0.5;
        // A path's weight in bends is not a route's, and a route's φ is
        // damped about 0.
        let mut tuning = ControllerTuning::default();
        tuning.path.bend_contact_weight = 2.0;
        let weights = |goal| -> Vec<f64> {
            let r = references(&route_step(&config, goal), &config, &tuning, 0);
            assert!(r.stages.iter().all(|s| s.contact_angle == 0.0));
            r.stages.iter().map(|s| s.contact_weight).collect()
        };
        assert!(weights([1.5, 0.0]).iter().all(|&w| w == 0.5));
        // 45° to the left: the horizon begins on the route's arc, free, and
        // ends on its line, weighed.
        let (s, c) = std::f64::consts::FRAC_PI_4.sin_cos();
        let w = weights([1.5 * c, 1.5 * s]);
        assert_eq!(w[0], 0.0, "{w:?}");
        assert_eq!(w[w.len() - 1], 0.5, "{w:?}");
    }

    #[test]
    fn the_contact_angle_is_the_one_a_robot_carrying_the_box_round_a_bend_holds() {
        // Box centre on a circle of radius r about the origin, heading
        // along it (a left bend), the robot a lever behind it and offset d
        // along the face. Turn both a little about the centre: the robot's
        // motion is along its heading, θ_o − φ.
        let (lever, r, spread, d_max) = (0.463, 0.5, 0.12, 0.26);
        let d = -spread / r;
        let robot = |a: f64| {
            let heading = a + std::f64::consts::FRAC_PI_2;
            let (sin, cos) = heading.sin_cos();
            // Box frame (−L, d) in the world.
            let (bx, by) = (r * a.cos(), r * a.sin());
            [bx - lever * cos - d * sin, by - lever * sin + d * cos]
        };
        let (a, da) = (0.3, 1e-6);
        let (p, q) = (robot(a), robot(a + da));
        let robot_heading = (q[1] - p[1]).atan2(q[0] - p[0]);
        let phi = contact_angle(1.0 / r, lever, spread, d_max);
        let box_heading = a + std::f64::consts::FRAC_PI_2;
        assert!((box_heading - robot_heading - phi).abs() < 1e-5, "{phi}");
        // The contact's slide outwards takes it below the d = 0 angle.
        assert!(phi < (lever / r).atan() - 0.1, "{phi}");
        // A right bend mirrors it; a straight needs none; d stops at its
        // bound, nearer the d = 0 angle.
        assert_eq!(contact_angle(-1.0 / r, lever, spread, d_max), -phi);
        assert_eq!(contact_angle(0.0, lever, spread, d_max), 0.0);
        let bounded = contact_angle(1.0 / r, lever, spread, 0.1);
        assert!((bounded - (lever / r / (1.0 + 0.1 / r)).atan()).abs() < 1e-12);
    }

    /// A path step on `pieces` ([`BoxPath::along_arcs`]) at 0.15 m/s, the
    /// box at `progress`.
    fn path_step(config: &Config, pieces: &[(f64, f64)], progress: f64) -> Tracking {
        let points = BoxPath::along_arcs([0.0; 3], pieces);
        let path = Arc::new(BoxPath::new(points, None, 0.15, PathFinish::Stop).unwrap());
        Tracking {
            status: PathStatus {
                progress,
                remaining: path.length() - progress,
                lateral_error: 0.0,
                end_distance: path.length() - progress,
            },
            path,
            weight: config.mpc.path_weight,
            route: None,
            rerouted: false,
        }
    }

    #[test]
    fn in_a_bend_a_path_damps_the_contact_angle_about_the_one_the_bend_needs() {
        let config = Config::default();
        let lever = config.push_lever();
        let mut tuning = ControllerTuning::default();
        tuning.path.bend_contact_weight = 0.4;
        // 1 m straight, then a right arc of radius 0.8 m.
        let step = path_step(&config, &[(0.0, 1.0), (-1.25, 2.0)], 0.6);
        let r = references(&step, &config, &tuning, 0);
        let first = r.stages[0];
        assert_eq!(first.contact_weight, config.mpc.contact_angle_weight);
        assert_eq!(first.contact_angle, 0.0);
        let last = r.stages[config.mpc.horizon - 1];
        assert!(last.heading < -0.2, "in the arc: {last:?}");
        assert_eq!(last.contact_weight, 0.4);
        let spread = (config.object.depth.powi(2) + config.object.width.powi(2)) / 4.0;
        let want = contact_angle(-1.25, lever, spread, config.d_max());
        assert!((last.contact_angle - want).abs() < 1e-3, "{last:?}, {want}");
        // Off (0), the bend leaves φ free and the straight damps it to 0.
        tuning.path.bend_contact_weight = 0.0;
        let off = references(&step, &config, &tuning, 0);
        assert!(off.stages.iter().all(|s| s.contact_angle == 0.0));
        assert_eq!(off.stages[config.mpc.horizon - 1].contact_weight, 0.0);
    }

    #[test]
    fn past_the_end_of_a_path_that_stops_the_references_run_on() {
        let config = Config::default();
        let tuning = ControllerTuning::default();
        let mut step = route_step(&config, [0.3, 0.0]);
        step.route = None;
        let r = references(&step, &config, &tuning, 0);
        let end = step.path.end_goal();
        let last = r.stages.last().unwrap();
        assert!(last.point[0] > end[0] + 0.5, "{last:?}");
        assert_eq!(last.lateral_weight, config.mpc.route_weight);
    }

    #[test]
    fn a_path_reference_slows_where_the_path_bends_when_asked() {
        let config = Config::default();
        let mut tuning = ControllerTuning::default();
        // A 0.5 m radius arc at 0.15 m/s: the box turns at 0.3 rad/s.
        let points = BoxPath::along_arcs([0.0; 3], &[(2.0, 3.0)]);
        let path = Arc::new(BoxPath::new(points, None, 0.15, PathFinish::Stop).unwrap());
        let step = Tracking {
            path: path.clone(),
            status: PathStatus {
                progress: 0.5,
                remaining: path.length() - 0.5,
                lateral_error: 0.0,
                end_distance: 1.0,
            },
            weight: config.mpc.path_weight,
            route: None,
            rerouted: false,
        };
        tuning.path.bend_turn_rate_fraction = 0.0;
        let free = references(&step, &config, &tuning, 0);
        assert!(spacing(&free).iter().all(|&d| (d - 0.015).abs() < 1e-4));
        // At most 0.4 of omega_max (0.2 rad/s) round 0.5 m: 0.1 m/s.
        tuning.path.bend_turn_rate_fraction = 0.4;
        let slowed = references(&step, &config, &tuning, 0);
        assert!(spacing(&slowed).iter().all(|&d| (d - 0.01).abs() < 1e-4));
    }
}
