//! Settings of the optimal control problem (docs/model.md section 5) and its solve.

use freepush_model::params::{check_positive, check_range, ParamError};
use serde::{Deserialize, Serialize};

/// How the OCP gives Ipopt the Hessian of the Lagrangian.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HessianStrategy {
    /// Exact second derivatives (forward-over-reverse duals).
    #[default]
    Exact,
    /// Ipopt's limited-memory quasi-Newton (L-BFGS) approximation.
    LimitedMemory,
}

/// Which linear solver factors Ipopt's KKT systems.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolver {
    /// MUMPS, as Debian's Ipopt is built.
    #[default]
    Mumps,
    /// freepush's own band-following sparse LDLᵀ (`freepush_ipopt::kkt`),
    /// handed to Ipopt as its MA27: the same steps at a fraction of MUMPS's
    /// per-solve bookkeeping (docs/decisions/kkt-solver.md).
    Structured,
}

/// What the OCP lets the contact do (docs/model.md section 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MpcMode {
    /// Free pushing, the paper's method: the box turns and slides on the
    /// robot (φ and d are states of the contact dynamics).
    #[default]
    Free,
    /// The stable-pushing baseline (paper Fig. 6): the contact is held
    /// sticking, φ and d stay at their measured values over the horizon
    /// and robot and box move as one body, with the robot's path curvature
    /// bounded by the contact's friction cone (`stable_contact_mu`).
    Stable,
}

/// Longest step budget a request may ask for, ms. A budget is wall-clock
/// time a solver worker is held; ten seconds is far beyond any control
/// loop and bounds what one request can take from the others.
pub const MAX_DEADLINE_MS: f64 = 10_000.0;
/// Longest actuation delay the controller predicts over, control periods.
pub const MAX_DELAY_PERIODS: usize = 5;
/// Most Ipopt iterations per solve a request may ask for.
pub const MAX_ITER: u32 = 10_000;

/// Settings of the optimal control problem and its solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcSettings {
    /// Number of intervals N. Default 50 (the paper uses 30, which stalls
    /// short of goals off the pushing axis; docs/decisions/horizon.md). Range
    /// [2, 200].
    pub horizon: usize,
    /// Sampling time δt, s. Default 0.1. Range [0.001, 1].
    pub dt: f64,
    /// RK4 steps per interval in the OCP's dynamics. Default 1. Range [1, 20].
    pub substeps: usize,
    /// Terminal weight diag(Q) on the object pose `[x, y, θ]`. Default
    /// `[1, 1, 0]` (the goal is a position; heading free). The heading term
    /// is `2 (1 - cos Δθ)`, which is Δθ² near the goal and smooth
    /// everywhere. Each in [0, 10⁶].
    pub q: [f64; 3],
    /// Control weight diag(R) on `[a, ξ]`. Default `[1e-3, 1e-3]`. Each in
    /// [0, 10⁶].
    pub r: [f64; 2],
    /// Pose goals without routes (`routes` false): weight of the object's
    /// squared distance to the goal at every interval (a stage cost; with
    /// routes, `route_terminal_weight` takes its place). Default 0, the
    /// paper's terminal cost alone, chosen on the physics plant
    /// (docs/decisions/routes.md): there any
    /// stage weight (1e-4 to 1e-3 measured) makes plans that rush the box at
    /// the goal, let it drift sideways and stall a few centimetres short
    /// (0.001 reached 4 of 13 nominal goals, 0 reached 13 of 13). On the
    /// model plant 0.001 arrives faster (median time ratio 1.7 against
    /// 2.5). Range [0, 10⁶].
    pub stage_position_weight: f64,
    /// Weight of φ², the object's yaw on the robot (rad²), at the states
    /// of the horizon whose reference lies on a straight part of a route or
    /// a path (a stage cost beyond the paper's; the terminal-cost problem
    /// has none, and turns are left free, since φ is what turns the box).
    /// On a Coulomb floor the box swings across its line as φ swings, and
    /// where that swing stands when the box comes to its goal decides
    /// whether it arrives within 0.03 m or passes beside it. Default 0.03,
    /// chosen on the physics plant over goals at 1.1–2.5 m and 0°–±60°
    /// (docs/decisions/contact-angle-weight.md):
    /// within 0.03 m it reached 120 of 126 goals against 98 with 0, and
    /// within the session's default 0.05 m all 84 it was run on in both,
    /// with the median time ratio 2.58 → 2.27 (realistic rows). It costs
    /// new routes on a few model-plant goals (the offset start, 1.25 m at
    /// ±45°). Range [0, 10⁶].
    pub contact_angle_weight: f64,
    /// Bound on |φ|, the object's yaw relative to the robot, degrees.
    /// Default 60. Range [1, 89].
    pub phi_max_deg: f64,
    /// Margin kept from the face's ends: |d| ≤ width/2 - d_margin, m.
    /// Default 0.02 (so the paper's start at d = 0.25 m on the 0.585 m face
    /// is inside the bounds). Range [0, width/2).
    pub d_margin: f64,
    /// When set, the path constraint f_n ≥ min_push_force (N) at every
    /// interval. Default none. Range [0, 10⁴].
    pub min_push_force: Option<f64>,
    /// Wall-clock budget of one control step (all solves it makes), ms.
    /// Default 50 (a 60 ms budget minus a margin for transport). Range
    /// [1, 10000].
    pub deadline_ms: f64,
    /// Ipopt iteration limit per solve. Default 100. Range [1, 10000].
    pub max_iter: u32,
    /// Iterations after which a warm-started solve (from the previous
    /// plan, or a cold-start template) stops at the first iterate whose
    /// dynamics are violated by at most `truncate_violation`, instead of
    /// iterating on to convergence: the next step goes on from that plan
    /// (a real-time iteration scheme). 0 runs every solve to convergence.
    /// Default 4, chosen on the physics plant with mismatch and noise
    /// (docs/decisions/iteration-budgets.md):
    /// the same goals reached as with no budget, at half the tail
    /// latency; 3 left one realistic box 4–6 cm beside its goal. Range
    /// [0, 10000]; at or above `max_iter` it has no effect.
    pub warm_iterations: u32,
    /// The same for a solve from rolled-out guesses (a cold start without
    /// a template, a moved goal, a restart of a parked plan): it stops at
    /// the first iterate from this one on within `truncate_violation`, and
    /// the warm steps after it go on from its plan. 0 runs such solves to
    /// convergence. Default 6, chosen on the physics plant
    /// (docs/decisions/iteration-budgets.md): the first step in
    /// about half the time (18 against 34 ms), the same goals reached; 4
    /// lost two realistic goals. Range [0, 10000]; at or above `max_iter`
    /// it has no effect.
    pub cold_iterations: u32,
    /// Largest constraint violation of a plan a solve may stop at after
    /// `warm_iterations` or `cold_iterations`: Ipopt's max-norm `inf_pr`,
    /// which is in the states' units (m, rad, m/s, rad/s over one interval)
    /// wherever Ipopt's gradient-based scaling leaves a dynamics row
    /// unscaled (a row whose largest gradient is below 100).
    /// Default 0.05. Range [0, 10].
    pub truncate_violation: f64,
    /// Hessian strategy. Default `exact` (faster and more robust than the
    /// limited-memory approximation; docs/decisions/mumps-and-ipopt-options.md).
    pub hessian: HessianStrategy,
    /// Linear solver of Ipopt's KKT systems. Default `mumps`; `structured`
    /// is ours (docs/decisions/kkt-solver.md). Both end at the same plans.
    pub linear_solver: LinearSolver,
    /// Ipopt's convergence tolerance. Default 1e-4 (tighter costs
    /// iterations and buys nothing measurable in closed loop). Range
    /// [1e-15, 1].
    pub tol: f64,
    /// Path goals only: weight of the box's squared distance across the
    /// path to its reference at every interval (the reference advances
    /// along the path at the path's speed from the box's progress).
    /// Default 5: the physics plant's realistic `s_curve` then arrives on
    /// every draw (at 3 it passed its end 0.07 m beside on one in seven,
    /// the bumper's friction swinging the box inside the last arc), with
    /// `path_lag_fraction` (docs/decisions/paths.md). Range [0, 10⁶].
    pub path_weight: f64,
    /// Path goals and routes: weight of the error *along* the path (lag behind
    /// or lead on the reference) as a fraction of `path_weight`, the
    /// weight across it. Below 1, a box that lags is pulled back onto the
    /// path rather than along a chord to the reference (1 cut the corners
    /// of the S-curve by 0.11 m on the physics plant, 0.1 stalled it).
    /// Default 0.3. Range [0, 1].
    pub path_lag_fraction: f64,
    /// Pose goals get a route: a new goal gets a path drawn from the box
    /// along the robot's heading
    /// (an arc of `route_radius` towards the goal, then straight to it),
    /// tracked as a path goal is, with `route_weight` for `path_weight`.
    /// A goal inside the turning circle is reached by going straight on
    /// first if it is beside or behind the box, and by a tighter turn if it
    /// is ahead; a box that comes to the end of its route beside the goal,
    /// or swings wide of a tighter turn, is finished by the terminal cost,
    /// whose stage weight is then `route_terminal_weight`. False plans with
    /// the terminal cost alone (the paper's formulation), with
    /// `stage_position_weight`. Default true, chosen on the physics plant
    /// (docs/decisions/routes.md: median time ratio 2.5 against 5.2, every
    /// goal reached). (It was `route_speed` 0 before it had a name of its
    /// own, which still reads as `routes` false: [`crate::convert`].)
    pub routes: bool,
    /// Pose goals with a route: box speed along the route's turns and its
    /// approach, m/s (`route_cruise_speed` on its straight parts). Default
    /// 0.2 (docs/decisions/routes.md). Range (0, robot.v_max].
    pub route_speed: f64,
    /// Pose goals with a route: radius of the route's turn towards the
    /// goal, m. Range [0.05, 100].
    pub route_radius: f64,
    /// Pose goals with a route: the tracking weight, as `path_weight` is
    /// for paths (the error along the route weighs `path_lag_fraction` of
    /// it). Default 0.3. Range [0, 10⁶].
    pub route_weight: f64,
    /// Pose goals with a route: over its last this many metres the route's
    /// weights are `route_finish_factor` times as large, so the box closes
    /// its last centimetres of lateral offset before it passes the goal
    /// instead of passing beside it. 0 turns the finish off. Default 0.25:
    /// on the physics plant it made 0.03 m reachable
    /// (docs/decisions/route-finish.md). Range [0, 100].
    pub route_finish_length: f64,
    /// Pose goals with a route: how much heavier the route's weights are
    /// over its finish (`route_finish_length`). Default 8: with the delay
    /// estimated from a delivery's first five periods it gave the fewest
    /// goals passed beside at 0.03 m over seven seed sets of the physics
    /// plant's realistic rows (docs/decisions/route-finish.md). Range [1,
    /// 1000].
    pub route_finish_factor: f64,
    /// Pose goals with a route: box speed along the route's straight parts,
    /// m/s, up to `route_approach_length` before its end; the turns and
    /// the approach are followed at `route_speed`, where the robot's turn
    /// rate and the box's lateral swing limit what it can follow. Unset:
    /// `robot.v_max`. Set it to `route_speed` to follow the whole route at
    /// one speed (the behaviour before it existed). Default unset: over
    /// seven seed sets of the physics plant's realistic rows every goal
    /// still arrived within 0.03 m, with median time ratios 2.18–2.40
    /// against 2.46–2.61 and one new route against four or five; warm
    /// steps cost about 1 ms more (docs/decisions/routes.md). Range [0.001,
    /// robot.v_max].
    pub route_cruise_speed: Option<f64>,
    /// Pose goals with a route: over its last this many metres the box is
    /// brought in at `route_speed` instead of `route_cruise_speed`, so its
    /// lateral swing has died down when it comes to the goal. A box that
    /// comes within 0.5 m of the approach calm (less than 2 cm off the line,
    /// |φ| under 4°) runs on at the cruise speed while it stays calm (server
    /// `controller` module). Default 0.5 (0.4 and 0.3 arrived sooner and
    /// needed new routes on more draws). Range [0, 100].
    pub route_approach_length: f64,
    /// Pose goals with a route: the weight of the object's squared
    /// distance to the goal at every interval of the plans made with the
    /// terminal cost, in place of `stage_position_weight`. They finish
    /// where a route does not: a box that came to its route's end beside
    /// the goal or swung wide of a tight turn, and a goal too close ahead
    /// for a turn. Default 0.003: on the model plant `left60_1.0m`, whose
    /// tight turn swings wide there, arrives in 9.9 s instead of 13.2 (at
    /// 0.05 m; 10.3 instead of 15.2 at 0.03 m), and on the physics plant
    /// over seven seed sets only goals that had already taken a new route
    /// moved, by at most 0.2 s (docs/decisions/route-finish.md); 0.01 passed that goal beside at 0.03 m.
    /// Range [0, 10⁶].
    pub route_terminal_weight: f64,
    /// Free pushing (default) or the stable-pushing baseline, which holds
    /// φ and d at their measured values and bounds the curvature as the
    /// contact friction allows (see `stable_contact_mu`).
    pub mode: MpcMode,
    /// Control periods from an observation to the period in which the
    /// command of its reply is applied, beyond the period itself (the
    /// actuation delay of the robot stack): the controller plans from the
    /// state predicted that many periods ahead under the commands already
    /// sent, so the plan's first command is the one for when it takes
    /// effect. With `estimate_delay` on, where the estimate starts.
    /// Default 0. Range [0, 5].
    pub delay_periods: usize,
    /// Estimate the actuation delay online from the robot velocities the
    /// observations report against the commands sent, and plan with the
    /// estimate (server `delay` module). Default true: on the physics plant
    /// it found the realistic rows' one period and the nominal rows' none
    /// (docs/decisions/delay-estimate.md).
    pub estimate_delay: bool,
    /// Stable mode only: the robot-box contact friction μ_c that bounds
    /// the path curvature of a sticking push, `κ ∈ [-μ_c / (s + μ_c d),
    /// μ_c / (s - μ_c d)]` with `s = depth/2 + radius` (server `ocp`
    /// module). Default 0.1, the physics plant's bumper. Range [0, 2].
    pub stable_contact_mu: f64,
}

impl Default for MpcSettings {
    fn default() -> Self {
        Self {
            horizon: 50,
            dt: 0.1,
            substeps: 1,
            q: [1.0, 1.0, 0.0],
            r: [1e-3, 1e-3],
            stage_position_weight: 0.0,
            contact_angle_weight: 0.03,
            phi_max_deg: 60.0,
            d_margin: 0.02,
            min_push_force: None,
            deadline_ms: 50.0,
            max_iter: 100,
            warm_iterations: 4,
            cold_iterations: 6,
            truncate_violation: 0.05,
            hessian: HessianStrategy::default(),
            linear_solver: LinearSolver::default(),
            tol: 1e-4,
            path_weight: 5.0,
            path_lag_fraction: 0.3,
            routes: true,
            route_speed: 0.2,
            route_radius: 0.6,
            route_weight: 0.3,
            route_finish_length: 0.25,
            route_finish_factor: 8.0,
            route_cruise_speed: None,
            route_approach_length: 0.5,
            route_terminal_weight: 0.003,
            mode: MpcMode::default(),
            stable_contact_mu: 0.1,
            delay_periods: 0,
            estimate_delay: true,
        }
    }
}

/// `value` in `[lo, hi]`, or an error naming `field`.
pub fn check_count(field: &str, value: usize, lo: usize, hi: usize) -> Result<(), ParamError> {
    if (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(ParamError::new(
            field,
            format!("must be in [{lo}, {hi}], got {value}"),
        ))
    }
}

impl MpcSettings {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_count("mpc.horizon", self.horizon, 2, 200)?;
        check_positive("mpc.dt", self.dt)?;
        check_range("mpc.dt", self.dt, 0.001, 1.0)?;
        check_count("mpc.substeps", self.substeps, 1, 20)?;
        for (i, q) in self.q.iter().enumerate() {
            check_range(&format!("mpc.q[{i}]"), *q, 0.0, 1e6)?;
        }
        for (i, r) in self.r.iter().enumerate() {
            check_range(&format!("mpc.r[{i}]"), *r, 0.0, 1e6)?;
        }
        check_range(
            "mpc.stage_position_weight",
            self.stage_position_weight,
            0.0,
            1e6,
        )?;
        check_range(
            "mpc.contact_angle_weight",
            self.contact_angle_weight,
            0.0,
            1e6,
        )?;
        check_range("mpc.phi_max_deg", self.phi_max_deg, 1.0, 89.0)?;
        check_range("mpc.d_margin", self.d_margin, 0.0, 10.0)?;
        if let Some(f) = self.min_push_force {
            check_range("mpc.min_push_force", f, 0.0, 1e4)?;
            // The push force is that of the free (frictionless) contact;
            // a sticking contact's is another, which the OCP does not model.
            if self.mode == MpcMode::Stable {
                return Err(ParamError::new(
                    "mpc.min_push_force",
                    "is not available with mode = stable",
                ));
            }
        }
        check_range("mpc.deadline_ms", self.deadline_ms, 1.0, MAX_DEADLINE_MS)?;
        check_count("mpc.max_iter", self.max_iter as usize, 1, MAX_ITER as usize)?;
        // Not bounded by max_iter: a budget at or above it never stops a
        // solve before max_iter does, and a configuration that lowers
        // max_iter alone stays valid.
        check_count(
            "mpc.warm_iterations",
            self.warm_iterations as usize,
            0,
            MAX_ITER as usize,
        )?;
        check_count(
            "mpc.cold_iterations",
            self.cold_iterations as usize,
            0,
            MAX_ITER as usize,
        )?;
        check_range("mpc.truncate_violation", self.truncate_violation, 0.0, 10.0)?;
        check_range("mpc.tol", self.tol, 1e-15, 1.0)?;
        check_range("mpc.path_weight", self.path_weight, 0.0, 1e6)?;
        check_range("mpc.path_lag_fraction", self.path_lag_fraction, 0.0, 1.0)?;
        check_positive("mpc.route_speed", self.route_speed)?;
        check_range("mpc.route_speed", self.route_speed, 0.0, 5.0)?;
        check_range("mpc.route_radius", self.route_radius, 0.05, 100.0)?;
        check_range("mpc.route_weight", self.route_weight, 0.0, 1e6)?;
        check_range(
            "mpc.route_finish_length",
            self.route_finish_length,
            0.0,
            100.0,
        )?;
        check_range(
            "mpc.route_finish_factor",
            self.route_finish_factor,
            1.0,
            1000.0,
        )?;
        if let Some(c) = self.route_cruise_speed {
            check_range("mpc.route_cruise_speed", c, 1e-3, 5.0)?;
        }
        check_range(
            "mpc.route_approach_length",
            self.route_approach_length,
            0.0,
            100.0,
        )?;
        check_range(
            "mpc.route_terminal_weight",
            self.route_terminal_weight,
            0.0,
            1e6,
        )?;
        check_count(
            "mpc.delay_periods",
            self.delay_periods,
            0,
            MAX_DELAY_PERIODS,
        )?;
        check_range("mpc.stable_contact_mu", self.stable_contact_mu, 0.0, 2.0)
    }

    /// Bound on |φ|, rad.
    pub fn phi_max(&self) -> f64 {
        self.phi_max_deg.to_radians()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lowering_max_iter_alone_keeps_the_iteration_budgets_valid() {
        let m = MpcSettings {
            max_iter: 3,
            ..MpcSettings::default()
        };
        assert!(m.warm_iterations > m.max_iter && m.cold_iterations > m.max_iter);
        assert_eq!(m.validate(), Ok(()));
        let off = MpcSettings {
            warm_iterations: 0,
            cold_iterations: 0,
            truncate_violation: 0.0,
            ..MpcSettings::default()
        };
        assert_eq!(off.validate(), Ok(()));
        let too_many = MpcSettings {
            warm_iterations: MAX_ITER + 1,
            ..MpcSettings::default()
        };
        assert_eq!(
            too_many.validate().unwrap_err().field,
            "mpc.warm_iterations"
        );
    }
}
