//! The *finish* stage: how a route brings the box in to its goal. Its
//! approach slows the box so that its swing across the line dies down
//! before the goal, unless the box comes near calm ([`approach`]); a box
//! off its line near the end is brought in slowly ([`slow`]); and a box
//! that has come to the route's end without arriving is left to the
//! terminal cost ([`route_ended`]). Arrival itself is the caller's to
//! judge, on the session's goal tolerance.

use freepush_config::PathStatus;

use super::tuning::{radians, CalmTuning, RouteTuning, SlowFinishTuning, TightTurnTuning};

/// Whether the box, at `status` on its route (`tight` for a tight turn),
/// is done with it: at its end, or swung wide of a tight turn.
pub(super) fn route_ended(
    status: PathStatus,
    tight: bool,
    route: &RouteTuning,
    tight_turn: &TightTurnTuning,
) -> bool {
    let off_tight = tight && status.lateral_error.abs() > tight_turn.off_route;
    status.remaining < route.end || off_tight
}

/// The approach of a route this step, and whether the box is still calm:
/// `configured` (`mpc.route_approach_length`) unless the box, at `status`
/// on the route with the measured contact angle `phi`, has come within
/// `calm.look` of the approach calm and has not `swung` since.
pub(super) fn approach(
    configured: f64,
    status: PathStatus,
    phi: f64,
    swung: bool,
    calm: &CalmTuning,
) -> (f64, bool) {
    if !calm.enabled {
        return (configured, false);
    }
    if swung || status.remaining >= configured + calm.look {
        return (configured, !swung);
    }
    let is_calm = status.lateral_error.abs() < calm.lateral && phi.abs() < radians(calm.phi_deg);
    (if is_calm { 0.0 } else { configured }, is_calm)
}

/// Whether a box at `status` on its route is brought in slowly: near the
/// end and farther off the line than the finish closes at speed, for a
/// goal `tolerance` (the session's `goal_tolerance`).
pub(super) fn slow(status: PathStatus, tolerance: f64, tuning: &SlowFinishTuning) -> bool {
    tuning.enabled
        && status.remaining < tuning.length
        && status.lateral_error.abs() > tuning.offset_fraction * tolerance
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(remaining: f64, lateral_error: f64) -> PathStatus {
        PathStatus {
            progress: 1.0,
            remaining,
            lateral_error,
            end_distance: remaining,
        }
    }

    #[test]
    fn a_calm_box_near_the_end_of_its_route_needs_no_approach() {
        let calm = CalmTuning::default();
        let approach = |s, phi_deg: f64, swung| approach(0.5, s, radians(phi_deg), swung, &calm);
        // Farther out the approach stays, calm or not.
        assert_eq!(approach(at(1.2, 0.0), 0.0, false), (0.5, true));
        // Within the look-ahead, calm: none.
        assert_eq!(approach(at(0.9, 0.01), 2.0, false), (0.0, true));
        assert_eq!(approach(at(0.3, -0.01), -2.0, false), (0.0, true));
        // Off the line, or turned on the robot: the approach, and it stays.
        assert_eq!(approach(at(0.9, 0.03), 0.0, false), (0.5, false));
        assert_eq!(approach(at(0.9, 0.0), 5.0, false), (0.5, false));
        assert_eq!(approach(at(0.3, 0.0), 0.0, true), (0.5, false));
        assert_eq!(approach(at(1.2, 0.0), 0.0, true), (0.5, false));
        // Off: the approach always.
        let off = CalmTuning {
            enabled: false,
            ..calm
        };
        assert_eq!(
            super::approach(0.5, at(0.9, 0.0), 0.0, false, &off),
            (0.5, false)
        );
    }

    #[test]
    fn a_box_off_its_line_near_the_end_is_slowed_by_the_tolerance() {
        let tuning = SlowFinishTuning::default();
        // 3 cm off, 0.1 m from the end: more than 0.73 of 0.03, not of 0.05.
        assert!(slow(at(0.1, 0.03), 0.03, &tuning));
        assert!(!slow(at(0.1, 0.03), 0.05, &tuning));
        // Farther from the end, or off: never.
        assert!(!slow(at(0.2, 0.03), 0.03, &tuning));
        let off = SlowFinishTuning {
            enabled: false,
            ..tuning
        };
        assert!(!slow(at(0.1, 0.03), 0.03, &off));
    }

    #[test]
    fn a_route_ends_at_its_end_or_wide_of_a_tight_turn() {
        let (route, tight) = (RouteTuning::default(), TightTurnTuning::default());
        assert!(route_ended(at(0.005, 0.0), false, &route, &tight));
        assert!(!route_ended(at(0.5, 0.1), false, &route, &tight));
        assert!(route_ended(at(0.5, 0.1), true, &route, &tight));
        assert!(!route_ended(at(0.5, 0.05), true, &route, &tight));
    }
}
