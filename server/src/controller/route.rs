//! The route planner of pose goals (the goal stage's, [`super::goal`]): an
//! arc and a line from the box to the goal, sampled as a [`BoxPath`] is,
//! which the controller then tracks as a path. Geometry only.

use freepush_config::path::MIN_SEGMENT;
use freepush_config::BoxPath;

/// Whether `goal` is inside the circle of radius `radius` that a box at
/// `start` (as for [`route`]) turns on towards it.
pub fn inside_turn(start: [f64; 3], goal: [f64; 2], radius: f64) -> bool {
    let (gx, gy) = in_frame(start, goal);
    gx.hypot(gy.abs() - radius) < radius
}

/// `goal` in the frame of the pose `start`: ahead, and to the left.
fn in_frame(start: [f64; 3], goal: [f64; 2]) -> (f64, f64) {
    let (sin, cos) = start[2].sin_cos();
    let (dx, dy) = (goal[0] - start[0], goal[1] - start[1]);
    (cos * dx + sin * dy, -sin * dx + cos * dy)
}

/// A route for a box at `start` (a pose `[x, y, θ]`, θ its direction of
/// travel) to the position `goal`: an arc of radius `radius` that turns
/// the box towards the goal, then a straight line to it, sampled as
/// [`BoxPath::along_arcs`] does; the last point is the goal. A goal inside
/// that turning circle (close beside the box) is reached by going straight
/// on first, far enough that the goal is `lead_in_margin` of a radius
/// outside the circle of the turn that follows, so the route still ends
/// with a straight approach. `None` for a goal on the box.
pub fn route(
    start: [f64; 3],
    goal: [f64; 2],
    radius: f64,
    lead_in_margin: f64,
) -> Option<Vec<[f64; 2]>> {
    // The goal in the start frame, mirrored to the left.
    let (mut gx, gy) = in_frame(start, goal);
    let side = if gy < 0.0 { -1.0 } else { 1.0 };
    let gy = gy.abs();
    let mut pieces = Vec::with_capacity(3);
    let r = radius;
    if gx.hypot(gy) < MIN_SEGMENT {
        return None;
    }
    if gx.hypot(gy - r) < r {
        let outside = r * (1.0 + lead_in_margin);
        let lead_in = gx + (outside * outside - (gy - r) * (gy - r)).sqrt();
        pieces.push((0.0, lead_in));
        gx -= lead_in;
    }
    if gy > 1e-12 || gx < 0.0 {
        let centre_to_goal = gx.hypot(gy - r);
        let beta = (r / centre_to_goal).min(1.0).acos();
        let gamma = (gy - r).atan2(gx);
        let turn = (gamma - beta + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::TAU);
        let line = (centre_to_goal * centre_to_goal - r * r).max(0.0).sqrt();
        if r * turn > MIN_SEGMENT {
            pieces.push((side / r, r * turn));
        }
        if line > MIN_SEGMENT {
            pieces.push((0.0, line));
        }
    } else {
        pieces.push((0.0, gx));
    }
    let mut points = BoxPath::along_arcs(start, &pieces);
    if let Some(last) = points.last_mut() {
        *last = goal;
    }
    Some(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use freepush_config::PathFinish;

    /// The default lead-in margin (`tuning.route.lead_in_margin`).
    fn lead_in() -> f64 {
        crate::controller::tuning::RouteTuning::default().lead_in_margin
    }

    /// Checks a route: it starts at the start along its heading, ends on
    /// the goal, turns with radius `radius` about the centre on the goal's
    /// side and then runs straight at the goal.
    fn check_route(start: [f64; 3], goal: [f64; 2], radius: f64) {
        let pts = route(start, goal, radius, lead_in()).unwrap();
        let path = BoxPath::new(pts.clone(), None, 0.2, PathFinish::Stop).unwrap();
        assert_eq!(pts[0], [start[0], start[1]]);
        assert_eq!(*pts.last().unwrap(), goal);
        let first = path.heading_at(1e-9);
        assert!(
            angle_gap(first, start[2]) < 0.05 / radius,
            "starts at heading {first}, not {}",
            start[2]
        );
        let (sin, cos) = start[2].sin_cos();
        let local_y = -sin * (goal[0] - start[0]) + cos * (goal[1] - start[1]);
        let side = if local_y < 0.0 { -1.0 } else { 1.0 };
        let centre = [
            start[0] - side * radius * sin,
            start[1] + side * radius * cos,
        ];
        // Every point is on the circle until the route leaves it, then on
        // the straight line to the goal (outside the circle).
        let on_circle: Vec<bool> = pts
            .iter()
            .map(|p| ((p[0] - centre[0]).hypot(p[1] - centre[1]) - radius).abs() < 1e-9)
            .collect();
        let leaves = on_circle.iter().position(|c| !c).unwrap_or(pts.len());
        assert!(leaves >= 1 && on_circle[leaves..].iter().all(|c| !c));
        if leaves < pts.len() {
            let tangent = pts[leaves - 1];
            let to_goal = (goal[1] - tangent[1]).atan2(goal[0] - tangent[0]);
            let along = path.heading_at(path.nearest(tangent).s + 1e-6);
            assert!(
                angle_gap(to_goal, along) < 1e-6,
                "{to_goal} against {along}"
            );
        }
    }

    fn angle_gap(a: f64, b: f64) -> f64 {
        let d = (a - b).rem_euclid(std::f64::consts::TAU);
        d.min(std::f64::consts::TAU - d)
    }

    #[test]
    fn routes_turn_towards_the_goal_then_run_straight_to_it() {
        // Straight ahead: one line.
        let pts = route([0.0, 0.0, 0.0], [1.5, 0.0], 1.0, lead_in()).unwrap();
        assert!(pts.iter().all(|p| p[1] == 0.0) && *pts.last().unwrap() == [1.5, 0.0]);
        // Left and right of the heading, far enough for the full radius.
        check_route([0.0, 0.0, 0.0], [1.0, 1.7], 1.0);
        check_route([0.0, 0.0, 0.0], [1.0, -1.7], 1.0);
        check_route([0.3, -0.2, 2.0], [-1.5, 1.0], 1.0);
        // Behind: the turn is longer than half a circle.
        check_route([0.0, 0.0, 0.0], [-2.0, 0.5], 1.0);
        check_route([0.0, 0.0, 0.0], [0.5, 0.866], 0.5);
        // Inside the turning circle: straight on first, until the goal is
        // lead_in() of a radius outside the circle of the turn.
        for (goal, r) in [([0.5, 0.866], 1.0), ([0.0, -0.5], 0.3), ([0.0, 0.6], 0.6)] {
            let pts = route([0.0, 0.0, 0.0], goal, r, lead_in()).unwrap();
            let lead: Vec<_> = pts.iter().take_while(|p| p[1] == 0.0).collect();
            let turn_at = lead.last().unwrap()[0];
            assert!(turn_at > goal[0], "{goal:?}: turns at x = {turn_at}");
            let centre = [turn_at, r * goal[1].signum()];
            let gap = (goal[0] - centre[0]).hypot(goal[1] - centre[1]);
            assert!(
                (gap - r * (1.0 + lead_in())).abs() < 1e-9,
                "{goal:?}: {gap}"
            );
            check_route([turn_at, 0.0, 0.0], goal, r);
        }
        // On the box: no route.
        assert_eq!(route([1.0, 2.0, 0.3], [1.0, 2.0], 0.3, lead_in()), None);
    }
}
