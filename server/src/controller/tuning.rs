//! The controller's tuning: every number that shapes how it plans a step
//! and that is not a user-facing setting of [`crate::config`]. One struct
//! per rule family, each with its documented default (the measurement
//! that chose it is in `docs/decisions/`) and a range
//! checked by `validate()`.
//!
//! These are not part of the public configuration schema (the API, the
//! JSON config, the README's table): a user has no reason to move them.
//! They exist so that `freepush-server bench --tuning FILE` (a JSON object
//! of the fields to change, the rest at their defaults) can vary a rule by
//! configuration, and switch a family off, rather than by editing code.

use freepush_config::mpc::check_count;
use freepush_model::params::check_range;
use freepush_model::ParamError;
use serde::{Deserialize, Serialize};

/// Every tuning of the controller's stages.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerTuning {
    pub solve: SolveTuning,
    pub restart: RestartTuning,
    pub stall: StallTuning,
    pub route: RouteTuning,
    pub tight_turn: TightTurnTuning,
    pub straight: StraightTuning,
    pub calm: CalmTuning,
    pub slow_finish: SlowFinishTuning,
    pub path: PathTuning,
    /// The online delay estimator's (`mpc.estimate_delay`).
    pub delay: crate::delay::DelayTuning,
    /// The cold-start templates' ([`crate::template`]).
    pub templates: crate::template::TemplateTuning,
    /// The online friction estimator's (`adaptation.enabled`).
    pub friction: crate::adapt::FrictionTuning,
}

impl ControllerTuning {
    /// Checks every field's range, naming it `tuning.<family>.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        self.solve.validate()?;
        self.restart.validate()?;
        self.stall.validate()?;
        self.route.validate()?;
        self.tight_turn.validate()?;
        self.straight.validate()?;
        self.calm.validate()?;
        self.slow_finish.validate()?;
        self.path.validate()?;
        self.delay.validate()?;
        self.templates.validate()?;
        self.friction.validate()
    }

    /// Reads a partial JSON object (absent fields keep their defaults) and
    /// checks it.
    pub fn from_json(text: &str) -> Result<Self, ParamError> {
        let mut de = serde_json::Deserializer::from_str(text);
        let tuning: Self = serde_path_to_error::deserialize(&mut de)
            .map_err(|e| freepush_config::json_error(e).under("tuning"))?;
        de.end()
            .map_err(|e| ParamError::new("tuning", format!("invalid JSON: {e}")))?;
        tuning.validate()?;
        Ok(tuning)
    }
}

/// Degrees to radians, as `deg · π / 180` (the order the defaults were
/// measured with).
pub(super) fn radians(deg: f64) -> f64 {
    deg * std::f64::consts::PI / 180.0
}

/// How a step's budget is spent and when a goal counts as moved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolveTuning {
    /// Part of a step's budget kept back from the solver, ms (at most
    /// `margin_fraction` of it): an iteration can run longer than the
    /// solver predicted from the ones before it, and the plan is built
    /// after the solve. Default 3.
    pub margin_ms: f64,
    /// The most of the budget the margin takes. Default 0.1.
    pub margin_fraction: f64,
    /// A restart solve starts only with this much of the budget left, ms:
    /// its set-up and first iteration alone take about that (cold,
    /// N = 50). Default 4.
    pub min_restart_solve_ms: f64,
    /// Another restart guess is solved only if this many times the last
    /// restart solve's time is left: a solve like the last one must fit.
    /// Default 1.5.
    pub next_solve_factor: f64,
    /// Fraction of the budget a template's solve may take at most, so
    /// that a template that turns out a poor start leaves the rollouts
    /// time for theirs. Default 0.5.
    pub template_fraction: f64,
    /// A goal that moves farther than this, m, starts the next step from
    /// the rolled-out guesses instead of the warm start: the previous
    /// solution and its multipliers belong to the old goal, and from them
    /// Ipopt took 3-5 deadline-cut steps (~100 iterations) to converge,
    /// against 12-20 iterations from a fresh guess (docs/decisions/templates.md). A
    /// routed goal that moves this far gets a new route. Default 0.05.
    pub goal_change: f64,
    /// Budget of each solve of [`super::Controller::seed_templates`], ms:
    /// enough for a cold start to converge (12–15 iterations, about
    /// 35 ms). Default 500.
    pub seed_deadline_ms: f64,
}

impl Default for SolveTuning {
    fn default() -> Self {
        Self {
            margin_ms: 3.0,
            margin_fraction: 0.1,
            min_restart_solve_ms: 4.0,
            next_solve_factor: 1.5,
            template_fraction: 0.5,
            goal_change: 0.05,
            seed_deadline_ms: 500.0,
        }
    }
}

impl SolveTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range("tuning.solve.margin_ms", self.margin_ms, 0.0, 1000.0)?;
        check_range(
            "tuning.solve.margin_fraction",
            self.margin_fraction,
            0.0,
            0.9,
        )?;
        check_range(
            "tuning.solve.min_restart_solve_ms",
            self.min_restart_solve_ms,
            0.0,
            1000.0,
        )?;
        check_range(
            "tuning.solve.next_solve_factor",
            self.next_solve_factor,
            0.0,
            100.0,
        )?;
        check_range(
            "tuning.solve.template_fraction",
            self.template_fraction,
            0.05,
            1.0,
        )?;
        check_range("tuning.solve.goal_change", self.goal_change, 0.0, 10.0)?;
        check_range(
            "tuning.solve.seed_deadline_ms",
            self.seed_deadline_ms,
            1.0,
            60_000.0,
        )
    }
}

/// Restarts from rolled-out guesses when a step has no usable plan: the
/// guesses are solved in order of promise until one moves the object (a
/// plan that parks it, as at the terminal cost's turn-in-place stationary
/// point, does not count).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RestartTuning {
    /// A plan is parked when it moves the object less than this over the
    /// whole horizon, m... Default 0.02.
    pub stuck_motion: f64,
    /// ...while the object is farther than this from the goal, m.
    /// Default 0.05.
    pub stuck_distance: f64,
    /// Bearing of the goal from the robot's heading, rad, beyond which the
    /// guess turning towards it is tried first. Default 0.2.
    pub turn_first_bearing: f64,
    /// A guess accelerates to this fraction of `robot.v_max`, turning at
    /// this fraction of `robot.omega_max`. Default 0.5.
    pub guess_speed_fraction: f64,
}

impl Default for RestartTuning {
    fn default() -> Self {
        Self {
            stuck_motion: 0.02,
            stuck_distance: 0.05,
            turn_first_bearing: 0.2,
            guess_speed_fraction: 0.5,
        }
    }
}

impl RestartTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range("tuning.restart.stuck_motion", self.stuck_motion, 0.0, 10.0)?;
        check_range(
            "tuning.restart.stuck_distance",
            self.stuck_distance,
            0.0,
            10.0,
        )?;
        check_range(
            "tuning.restart.turn_first_bearing",
            self.turn_first_bearing,
            0.0,
            std::f64::consts::PI,
        )?;
        check_range(
            "tuning.restart.guess_speed_fraction",
            self.guess_speed_fraction,
            0.0,
            1.0,
        )
    }
}

/// Observed progress (issue 8): a step is *stalled* when the observed box
/// has come less than `motion` closer to the goal over the last `steps`
/// control steps while it is farther than `distance` from it. Judged on
/// what is observed, not on the plan: the model's soft friction lets a
/// plan expect the box to coast on when a real floor has stopped it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StallTuning {
    /// Default 10 (one second at 10 Hz).
    pub steps: usize,
    /// m. Default 0.005.
    pub motion: f64,
    /// m. Default 0.02.
    pub distance: f64,
}

impl Default for StallTuning {
    fn default() -> Self {
        Self {
            steps: 10,
            motion: 0.005,
            distance: 0.02,
        }
    }
}

impl StallTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_count("tuning.stall.steps", self.steps, 1, 10_000)?;
        check_range("tuning.stall.motion", self.motion, 0.0, 10.0)?;
        check_range("tuning.stall.distance", self.distance, 0.0, 10.0)
    }
}

/// A routed pose goal's end and its recovery.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RouteTuning {
    /// Arc length left on a route, m, below which the box has come to its
    /// end (and the terminal cost finishes). Default 0.01.
    pub end: f64,
    /// How many times one pose goal is given a new route after the box
    /// stalled under the terminal cost, typically because it passed
    /// beside the goal and ran on: free pushing cannot bring a box back to
    /// a goal behind it, so the new route from where it stopped loops
    /// round to the goal. Bounded, so that a goal no route reaches does
    /// not loop forever; 0 turns the recovery off. The two other
    /// recoveries measured on the physics plant (a restart round, and
    /// moving the target beyond the goal by the observed offset) did not
    /// reach more goals (docs/decisions/routes.md). Default 2.
    pub max_reroutes: u32,
    /// How far outside the turning circle, as a fraction of its radius, a
    /// route with a lead-in (for a goal beside or behind the box) puts the
    /// goal, so that what is left of the approach is straight. Default 1.
    pub lead_in_margin: f64,
}

impl Default for RouteTuning {
    fn default() -> Self {
        Self {
            end: 0.01,
            max_reroutes: 2,
            lead_in_margin: 1.0,
        }
    }
}

impl RouteTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range("tuning.route.end", self.end, 0.0, 10.0)?;
        check_range(
            "tuning.route.lead_in_margin",
            self.lead_in_margin,
            0.0,
            10.0,
        )?;
        if self.max_reroutes > 100 {
            return Err(ParamError::new(
                "tuning.route.max_reroutes",
                format!("must be in [0, 100], got {}", self.max_reroutes),
            ));
        }
        Ok(())
    }
}

/// A goal inside a route's turning circle and ahead of the box gets a
/// tighter turn instead of a route with a lead-in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TightTurnTuning {
    /// Off: every goal inside the turning circle gets the lead-in.
    /// Default on.
    pub enabled: bool,
    /// Bearing of the goal from the robot's heading, degrees, below which
    /// the tight turn plans it: 60° goals arrive that way, 90° ones need
    /// the lead-in. Default 75.
    pub lead_in_bearing_deg: f64,
    /// The turn's radius, as a fraction of the radius of the arc that ends
    /// on the goal: `left60_1.0m` then arrives on the physics plant in
    /// 3.3–3.8 times the straight-line time instead of 8.7–10.1 under the
    /// terminal cost (docs/decisions/routes.md). Default 0.8.
    pub radius_fraction: f64,
    /// The turn is followed at most at this fraction of the speed at which
    /// the robot's turn-rate bound just follows it... Default 0.87.
    pub speed_fraction: f64,
    /// ...and planned with the terminal cost instead when that is below
    /// this fraction of the route's speed. Default 0.75.
    pub min_speed_fraction: f64,
    /// Lateral error, m, at which a box has swung wide of a tight turn and
    /// the terminal cost takes over: on the model plant's soft friction
    /// the box slides outwards in the turn and would pass 0.1 m beside the
    /// goal. Default 0.09.
    pub off_route: f64,
}

impl Default for TightTurnTuning {
    fn default() -> Self {
        Self {
            enabled: true,
            lead_in_bearing_deg: 75.0,
            radius_fraction: 0.8,
            speed_fraction: 0.87,
            min_speed_fraction: 0.75,
            off_route: 0.09,
        }
    }
}

impl TightTurnTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range(
            "tuning.tight_turn.lead_in_bearing_deg",
            self.lead_in_bearing_deg,
            0.0,
            180.0,
        )?;
        check_range(
            "tuning.tight_turn.radius_fraction",
            self.radius_fraction,
            0.05,
            1.0,
        )?;
        check_range(
            "tuning.tight_turn.speed_fraction",
            self.speed_fraction,
            0.05,
            1.0,
        )?;
        check_range(
            "tuning.tight_turn.min_speed_fraction",
            self.min_speed_fraction,
            0.0,
            1.0,
        )?;
        check_range("tuning.tight_turn.off_route", self.off_route, 0.0, 10.0)
    }
}

/// A path is straight at an arc length where its direction changes by
/// less than `turn` between `span` before and after it; there tracking
/// weighs the contact angle (`mpc.contact_angle_weight`) and a route
/// cruises (`mpc.route_cruise_speed`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StraightTuning {
    /// m. Default 0.1.
    pub span: f64,
    /// rad. Default 0.05.
    pub turn: f64,
}

impl Default for StraightTuning {
    fn default() -> Self {
        Self {
            span: 0.1,
            turn: 0.05,
        }
    }
}

impl StraightTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range("tuning.straight.span", self.span, 0.0, 10.0)?;
        check_range("tuning.straight.turn", self.turn, 0.0, std::f64::consts::PI)
    }
}

/// The calm approach: a route's approach (`mpc.route_approach_length`)
/// slows the box so that its swing across the line dies down before the
/// goal. A box that comes within `look` more than the approach of the
/// route's end calm (less than `lateral` off the line and |φ| below
/// `phi_deg`, as measured) needs none, and runs on at the cruise speed
/// until it is no longer calm; from then on the route keeps its approach.
/// The straight push then arrives in 5.3 s instead of 6.1 on both plants'
/// nominal rows (docs/decisions/route-finish.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalmTuning {
    /// Off: every route keeps its approach. Default on.
    pub enabled: bool,
    /// m. Default 0.5.
    pub look: f64,
    /// m. Default 0.02.
    pub lateral: f64,
    /// Degrees. Default 4.
    pub phi_deg: f64,
}

impl Default for CalmTuning {
    fn default() -> Self {
        Self {
            enabled: true,
            look: 0.5,
            lateral: 0.02,
            phi_deg: 4.0,
        }
    }
}

impl CalmTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range("tuning.calm.look", self.look, 0.0, 100.0)?;
        check_range("tuning.calm.lateral", self.lateral, 0.0, 10.0)?;
        check_range("tuning.calm.phi_deg", self.phi_deg, 0.0, 90.0)
    }
}

/// The slow finish: a box within `length` of its route's end and more than
/// `offset_fraction` of the goal tolerance off the line is brought in at
/// `speed` at most, so that the finish's weights close the offset before
/// it passes the goal. At 0.03 m of tolerance the physics plant's
/// realistic rows passed 8 of 91 goals 3–4 cm beside without it, each then
/// looping round on a new route for about 20 s; slowed none did, for
/// 0.1–0.4 s more on other goals (docs/decisions/route-finish.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlowFinishTuning {
    /// Default on.
    pub enabled: bool,
    /// m. Default 0.15.
    pub length: f64,
    /// Of the goal tolerance. Default 0.73.
    pub offset_fraction: f64,
    /// m/s. Default 0.08.
    pub speed: f64,
}

impl Default for SlowFinishTuning {
    fn default() -> Self {
        Self {
            enabled: true,
            length: 0.15,
            offset_fraction: 0.73,
            speed: 0.08,
        }
    }
}

impl SlowFinishTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range("tuning.slow_finish.length", self.length, 0.0, 100.0)?;
        check_range(
            "tuning.slow_finish.offset_fraction",
            self.offset_fraction,
            0.0,
            10.0,
        )?;
        check_range("tuning.slow_finish.speed", self.speed, 0.001, 10.0)
    }
}

/// How a path goal's references follow its bends
/// (docs/decisions/paths.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PathTuning {
    /// The reference slows where the path bends, so that the box's turn
    /// rate there (speed × curvature, the curvature judged over the push's
    /// lever) is at most this fraction of `robot.omega_max`; 0 never slows
    /// it. Default 0.3: round 0.5 m at 0.075 m/s instead of 0.15, which
    /// brought `tight_turn` on the physics plant from 0 of 7 draws at its
    /// end within 0.03 m to 6, and its lateral RMSE from 0.10 m to 0.028 m;
    /// bends of 1 m radius and wider are not slowed at 0.15 m/s
    /// (docs/decisions/paths.md).
    pub bend_turn_rate_fraction: f64,
    /// Over a path's last this many m (a path that stops at its end), the
    /// box is brought in as to a pose goal on the end: a route from where
    /// it is, the route's finish, and a miss's rule. 0 tracks the path to
    /// its end. Default 0.
    pub finish_length: f64,
    /// Weight of (φ − φ_ref)² where a path bends (where
    /// [`StraightTuning`] does not call it straight), 1/rad². Above 0,
    /// φ_ref is the contact angle a steady push of the model round the
    /// path's curvature (judged over the lever) holds
    /// (`reference::contact_angle`), on the path's straights too (under
    /// `mpc.contact_angle_weight`). 0 leaves φ free in bends and damps it
    /// towards 0 on straights. Routes are not affected. Default 0: over
    /// 7 draws at 0.03 m, 0.3 made every path worse on both plants (on the
    /// model plant `tight_turn` missed its end on 7 draws and `tight_s`
    /// stalled 1.24 m short on 7, against 0 and 1 at 0; on the physics
    /// plant `quarter_circle` arrived on 0 draws against 3–4), and so did
    /// the d = 0 angle `atan(lever κ)` at 0.03 and 0.3
    /// (docs/decisions/paths.md).
    pub bend_contact_weight: f64,
}

impl Default for PathTuning {
    fn default() -> Self {
        Self {
            bend_turn_rate_fraction: 0.3,
            finish_length: 0.0,
            bend_contact_weight: 0.0,
        }
    }
}

impl PathTuning {
    fn validate(&self) -> Result<(), ParamError> {
        check_range(
            "tuning.path.bend_turn_rate_fraction",
            self.bend_turn_rate_fraction,
            0.0,
            1.0,
        )?;
        check_range("tuning.path.finish_length", self.finish_length, 0.0, 100.0)?;
        check_range(
            "tuning.path.bend_contact_weight",
            self.bend_contact_weight,
            0.0,
            1000.0,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_a_partial_json_changes_only_what_it_names() {
        ControllerTuning::default().validate().unwrap();
        assert_eq!(
            ControllerTuning::from_json("{}").unwrap(),
            ControllerTuning::default()
        );
        let t = ControllerTuning::from_json(r#"{"calm": {"enabled": false}}"#).unwrap();
        assert!(!t.calm.enabled);
        assert_eq!(t.calm.look, CalmTuning::default().look);
        assert_eq!(t.slow_finish, SlowFinishTuning::default());
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            (r#"{"calm": {"look": -1}}"#, "tuning.calm.look"),
            (r#"{"stall": {"steps": 0}}"#, "tuning.stall.steps"),
            (
                r#"{"route": {"max_reroutes": 1000}}"#,
                "tuning.route.max_reroutes",
            ),
            (r#"{"calm": {"lok": 1}}"#, "tuning.calm.lok"),
            (
                r#"{"friction": {"min_segment": 2}}"#,
                "tuning.friction.min_segment",
            ),
            (
                r#"{"tight_turn": {"radius_fraction": 2}}"#,
                "tuning.tight_turn.radius_fraction",
            ),
        ];
        for (json, field) in cases {
            let e = ControllerTuning::from_json(json).unwrap_err();
            assert_eq!(e.field, field, "{json}: {e}");
        }
    }
}
