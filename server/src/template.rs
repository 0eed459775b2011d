//! Cold-start templates (issue 9): converged plans of earlier cold starts,
//! kept in the frame of the robot they started from, so that a later cold
//! start towards a similar goal, seen from the robot, begins from one
//! (moved to the robot's pose) instead of a rolled-out guess.
//!
//! The OCP is invariant under a rigid motion of the plane: moving every
//! planned robot pose by the motion that takes the template's start pose
//! to the new one, and rotating the multipliers of the position rows of
//! the dynamics the same way, gives the solution of the moved problem. So
//! a template for the same goal relative to the robot, from the same
//! contact and velocities, is already optimal, and a near one is a warm
//! start of a few iterations where a rollout needs a dozen or more
//! (docs/decisions/templates.md).

use freepush_ipopt::Solution;
use freepush_model::state::ix;
use freepush_model::{State, NX};

use crate::ocp::x_index;

/// The templates' tuning (part of the controller's,
/// [`crate::controller::ControllerTuning`]; not a user setting).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TemplateTuning {
    /// Templates kept per configuration (about 17 kB each at N = 50: the
    /// primal and the three multiplier vectors); the oldest that was not
    /// seeded goes first. Default 64.
    pub capacity: usize,
    /// How far a template may be from the start it is used for: goal
    /// position in the robot's frame, m (default 0.4); goal heading, rad
    /// (default 0.6); and the robot-relative state `[v, ω, φ, d, φ̇, ḋ]` in
    /// SI units (default `[0.1, 0.2, 0.2, 0.06, 0.2, 0.1]`). A template for
    /// a goal 0.39 m away (15° at 1.5 m) still started the physics plant's
    /// cold step in 4 iterations against 13 from a rollout
    /// (docs/decisions/templates.md).
    pub goal_position_tol: f64,
    pub goal_heading_tol: f64,
    pub state_tol: [f64; 6],
    /// A new template replaces an old one this close (in units of the
    /// tolerances), so that the kept ones spread over the goals seen.
    /// Default 0.25.
    pub same: f64,
    /// Rates `[v, ω, φ̇, ḋ]` below which a start is at rest (see
    /// [`Key::new`]). Default `[0.02, 0.05, 0.05, 0.02]`.
    pub rest: [f64; 4],
    /// The seeded grid's goals are at least this far from the box, m
    /// ([`seed_goals`]). Default 0.75.
    pub seed_min_distance: f64,
}

impl Default for TemplateTuning {
    fn default() -> Self {
        Self {
            capacity: 64,
            goal_position_tol: 0.4,
            goal_heading_tol: 0.6,
            state_tol: [0.1, 0.2, 0.2, 0.06, 0.2, 0.1],
            same: 0.25,
            rest: [0.02, 0.05, 0.05, 0.02],
            seed_min_distance: 0.75,
        }
    }
}

impl TemplateTuning {
    pub fn validate(&self) -> Result<(), freepush_model::ParamError> {
        use freepush_model::params::check_range;
        if !(1..=10_000).contains(&self.capacity) {
            return Err(freepush_model::ParamError::new(
                "tuning.templates.capacity",
                format!("must be in [1, 10000], got {}", self.capacity),
            ));
        }
        check_range(
            "tuning.templates.goal_position_tol",
            self.goal_position_tol,
            1e-6,
            100.0,
        )?;
        check_range(
            "tuning.templates.goal_heading_tol",
            self.goal_heading_tol,
            1e-6,
            10.0,
        )?;
        for (i, &t) in self.state_tol.iter().enumerate() {
            check_range(&format!("tuning.templates.state_tol[{i}]"), t, 1e-9, 100.0)?;
        }
        check_range("tuning.templates.same", self.same, 0.0, 1.0)?;
        for (i, &r) in self.rest.iter().enumerate() {
            check_range(&format!("tuning.templates.rest[{i}]"), r, 0.0, 100.0)?;
        }
        check_range(
            "tuning.templates.seed_min_distance",
            self.seed_min_distance,
            0.0,
            100.0,
        )
    }
}

/// Rates `[v, ω, φ̇, ḋ]` below which a start is at rest: only such starts
/// keep and use templates. A goal that changes while the box moves
/// starts from states too far apart for a template to be a good start:
/// under `freepush load` such templates cost more deadline misses than
/// they saved (docs/decisions/templates.md).
const REST_RATES: [usize; 4] = [ix::V, ix::OMEGA, ix::PHI_DOT, ix::D_DOT];

/// The robot-relative part of a state, the part a rigid motion keeps.
const RELATIVE: [usize; 6] = [ix::V, ix::OMEGA, ix::PHI, ix::D, ix::PHI_DOT, ix::D_DOT];

/// Where a cold start begins: the robot's pose, its relative state and the
/// goal in its frame.
#[derive(Debug, Clone, Copy)]
pub struct Key {
    tracking: bool,
    pose: [f64; 3],
    goal: [f64; 3],
    state: [f64; 6],
}

impl Key {
    /// The key of a solve from `x0` towards the pose goal `goal` (world
    /// frame), of the tracking problem or the terminal-cost one; `None`
    /// unless the robot and the box are at rest (`tuning.rest`).
    pub fn new(
        tracking: bool,
        x0: &State,
        goal: [f64; 3],
        tuning: &TemplateTuning,
    ) -> Option<Self> {
        let at_rest = REST_RATES
            .iter()
            .zip(tuning.rest)
            .all(|(&i, limit)| x0[i].abs() <= limit);
        at_rest.then(|| Self::any(tracking, x0, goal))
    }

    fn any(tracking: bool, x0: &State, goal: [f64; 3]) -> Self {
        let pose = [x0[ix::X], x0[ix::Y], x0[ix::THETA]];
        let (s, c) = pose[2].sin_cos();
        let (dx, dy) = (goal[0] - pose[0], goal[1] - pose[1]);
        // A route's problem tracks the route, whose end heading is its
        // line's: the goal's own heading does not enter it.
        let heading = if tracking {
            0.0
        } else {
            freepush_model::contact::wrap_angle(goal[2] - pose[2])
        };
        Self {
            tracking,
            pose,
            goal: [c * dx + s * dy, -s * dx + c * dy, heading],
            state: RELATIVE.map(|i| x0[i]),
        }
    }

    /// Distance to `other` in units of the tolerances (≤ 1: close enough),
    /// or `None` for the other problem.
    fn distance(&self, other: &Key, tuning: &TemplateTuning) -> Option<f64> {
        if self.tracking != other.tracking {
            return None;
        }
        let position = (self.goal[0] - other.goal[0]).hypot(self.goal[1] - other.goal[1]);
        let heading = freepush_model::contact::wrap_angle(self.goal[2] - other.goal[2]).abs();
        let state = self
            .state
            .iter()
            .zip(&other.state)
            .zip(&tuning.state_tol)
            .map(|((a, b), tol)| (a - b).abs() / tol)
            .fold(0.0, f64::max);
        Some(
            (position / tuning.goal_position_tol)
                .max(heading / tuning.goal_heading_tol)
                .max(state),
        )
    }
}

/// One kept template.
#[derive(Debug)]
struct Entry {
    key: Key,
    solution: Solution,
    /// Seeded ([`Templates::insert_seed`]): kept when the templates are full.
    seeded: bool,
}

/// The templates of one controller (one OCP configuration).
#[derive(Debug)]
pub struct Templates {
    /// Oldest first.
    entries: std::collections::VecDeque<Entry>,
    /// Buffers for the templates still to come: all `tuning.capacity` are
    /// allocated and written at the first insert, and a kept template is
    /// copied into one, so that filling the templates over the minutes adds
    /// no memory (a worker's remaining growth comes from elsewhere:
    /// docs/decisions/process-workers.md).
    spare: Vec<Solution>,
    enabled: bool,
    tuning: TemplateTuning,
}

impl Default for Templates {
    fn default() -> Self {
        Self::with_tuning(TemplateTuning::default())
    }
}

/// A solution of the sizes of `like`, every entry written (NaN) so that
/// its pages are resident from the start.
fn buffer_like(like: &Solution) -> Solution {
    let filled = |v: &Vec<f64>| vec![f64::NAN; v.len()];
    Solution {
        x: filled(&like.x),
        lambda: filled(&like.lambda),
        z_lower: filled(&like.z_lower),
        z_upper: filled(&like.z_upper),
    }
}

impl Templates {
    /// No templates yet, kept and used by `tuning`.
    pub fn with_tuning(tuning: TemplateTuning) -> Self {
        Self {
            entries: Default::default(),
            spare: Vec::new(),
            enabled: true,
            tuning,
        }
    }

    /// Turns templates off (none kept, none used) or on.
    pub fn set_enabled(&mut self, on: bool) {
        self.enabled = on;
        if !on {
            self.entries.clear();
            self.spare = Vec::new();
        }
    }

    /// Keeps `solution` as the template of `key`, in place of one that is
    /// very close to it; when all are taken, in place of the oldest that was
    /// not seeded (the oldest of all if every one was).
    pub fn insert(&mut self, key: Key, solution: &Solution) {
        self.keep(key, solution, false);
    }

    /// [`Templates::insert`] for a seeded template: later templates replace
    /// it only when they are very close to it, or when all are seeded.
    pub fn insert_seed(&mut self, key: Key, solution: &Solution) {
        self.keep(key, solution, true);
    }

    fn keep(&mut self, key: Key, solution: &Solution, seeded: bool) {
        if !self.enabled {
            return;
        }
        if self.entries.is_empty() && self.spare.is_empty() {
            self.spare = (0..self.tuning.capacity)
                .map(|_| buffer_like(solution))
                .collect();
        }
        let replaced = match self.nearest(&key, self.tuning.same) {
            Some(i) => self.entries.remove(i),
            None if self.entries.len() >= self.tuning.capacity => {
                let oldest = self.entries.iter().position(|e| !e.seeded).unwrap_or(0);
                self.entries.remove(oldest)
            }
            None => None,
        };
        let mut slot = replaced
            .map(|e| e.solution)
            .or_else(|| self.spare.pop())
            .unwrap_or_default();
        slot.clone_from(solution);
        self.entries.push_back(Entry {
            key,
            solution: slot,
            seeded,
        });
    }

    /// Templates kept.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether none is kept.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Templates kept, and buffers allocated for them.
    #[cfg(test)]
    fn counts(&self) -> (usize, usize) {
        (self.entries.len(), self.entries.len() + self.spare.len())
    }

    /// The entry closest to `key` within `within` tolerances.
    fn nearest(&self, key: &Key, within: f64) -> Option<usize> {
        self.entries
            .iter()
            .enumerate()
            .filter_map(|(i, e)| key.distance(&e.key, &self.tuning).map(|d| (i, d)))
            .filter(|&(_, d)| d <= within)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i)
    }

    /// The template closest to `key`, moved to its pose, into `out`;
    /// whether there was one. `horizon` is the OCP's.
    pub fn start_for(&self, key: &Key, horizon: usize, out: &mut Solution) -> bool {
        let Some(i) = self.nearest(key, 1.0) else {
            return false;
        };
        let entry = &self.entries[i];
        out.clone_from(&entry.solution);
        move_solution(out, entry.key.pose, key.pose, horizon);
        true
    }
}

/// The goals [`crate::controller::Controller::seed`] solves
/// for, in the frame of a box at rest ahead of the robot: a grid 0.5 m
/// apart from 0.5 m to 3 m ahead and 2 m to either side, at least 0.75 m
/// from the box. Every goal of that area at least 1 m from the box is
/// within 0.36 m of one, inside the 0.4 m a template is used for
/// (`goal_position_tol`).
pub fn seed_goals(tuning: &TemplateTuning) -> Vec<[f64; 2]> {
    let mut goals = Vec::new();
    for i in 1..=6 {
        for j in -4..=4 {
            let (x, y) = (0.5 * f64::from(i), 0.5 * f64::from(j));
            if x.hypot(y) >= tuning.seed_min_distance {
                goals.push([x, y]);
            }
        }
    }
    goals
}

/// Moves a solution planned from the robot pose `from` to one planned
/// from `to`: planned poses by the rigid motion between the two, the
/// multipliers of the position rows of the dynamics rotated with them
/// (the other rows, and the bounds, are invariant).
fn move_solution(solution: &mut Solution, from: [f64; 3], to: [f64; 3], horizon: usize) {
    let turn = to[2] - from[2];
    let (s, c) = turn.sin_cos();
    let rotate = |a: f64, b: f64| (c * a - s * b, s * a + c * b);
    for k in 1..=horizon {
        let i = x_index(k);
        let x = &mut solution.x;
        let (dx, dy) = rotate(x[i + ix::X] - from[0], x[i + ix::Y] - from[1]);
        x[i + ix::X] = to[0] + dx;
        x[i + ix::Y] = to[1] + dy;
        x[i + ix::THETA] += turn;
    }
    for k in 0..horizon {
        let j = NX * k;
        let l = &mut solution.lambda;
        (l[j + ix::X], l[j + ix::Y]) = rotate(l[j + ix::X], l[j + ix::Y]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default capacity.
    const CAPACITY: usize = 64;

    fn key_of(tracking: bool, x0: &State, goal: [f64; 3]) -> Option<Key> {
        Key::new(tracking, x0, goal, &TemplateTuning::default())
    }

    #[test]
    fn the_default_tuning_is_valid_and_a_bad_one_is_named() {
        let t = TemplateTuning::default();
        t.validate().unwrap();
        assert_eq!(t.capacity, CAPACITY);
        let bad = TemplateTuning {
            state_tol: [0.1, 0.2, 0.0, 0.06, 0.2, 0.1],
            ..t
        };
        assert_eq!(
            bad.validate().unwrap_err().field,
            "tuning.templates.state_tol[2]"
        );
    }

    fn state(pose: [f64; 3], phi: f64) -> State {
        let mut x = [0.0; NX];
        x[ix::X] = pose[0];
        x[ix::Y] = pose[1];
        x[ix::THETA] = pose[2];
        x[ix::PHI] = phi;
        x
    }

    #[test]
    fn a_goal_seen_alike_from_another_pose_finds_the_template() {
        let mut t = Templates::default();
        let key = key_of(false, &state([0.0, 0.0, 0.0], 0.0), [1.5, 0.5, 0.3]).unwrap();
        t.insert(key, &Solution::default());
        // The same goal relative to a robot moved and turned by 90°.
        let quarter = std::f64::consts::FRAC_PI_2;
        let moved = key_of(
            true,
            &state([2.0, 1.0, quarter], 0.0),
            [1.5, 2.5, 0.3 + quarter],
        )
        .unwrap();
        assert!(t.nearest(&moved, 1.0).is_none(), "the other problem");
        let moved = key_of(
            false,
            &state([2.0, 1.0, quarter], 0.0),
            [1.5, 2.5, 0.3 + quarter],
        )
        .unwrap();
        assert_eq!(t.nearest(&moved, 1.0), Some(0));
        // Another contact angle, or a goal 0.5 m away, is not close.
        let phi = key_of(false, &state([0.0, 0.0, 0.0], 0.3), [1.5, 0.5, 0.3]).unwrap();
        assert!(t.nearest(&phi, 1.0).is_none());
        let far = key_of(false, &state([0.0, 0.0, 0.0], 0.0), [1.5, 1.0, 0.3]).unwrap();
        assert!(t.nearest(&far, 1.0).is_none());
        // One 0.2 m away is kept beside it; a very near one replaces it.
        let beside = key_of(false, &state([0.0, 0.0, 0.0], 0.0), [1.5, 0.7, 0.3]).unwrap();
        t.insert(beside, &Solution::default());
        assert_eq!(t.entries.len(), 2);
        let same = key_of(false, &state([0.0, 0.0, 0.0], 0.0), [1.52, 0.5, 0.3]).unwrap();
        t.insert(same, &Solution::default());
        assert_eq!(t.entries.len(), 2);
        // A start in motion neither keeps nor finds templates.
        let mut moving = state([0.0, 0.0, 0.0], 0.0);
        moving[ix::V] = 0.1;
        assert!(key_of(false, &moving, [1.5, 0.5, 0.3]).is_none());
    }

    #[test]
    fn later_templates_take_the_place_of_the_oldest_unseeded_one() {
        let mut t = Templates::default();
        let key = |i: usize| {
            let goal = [1.0 + 0.5 * i as f64, 0.0, 0.0];
            key_of(false, &state([0.0, 0.0, 0.0], 0.0), goal).unwrap()
        };
        let seeds = CAPACITY - 2;
        for i in 0..seeds {
            t.insert_seed(key(i), &Solution::default());
        }
        for i in seeds..seeds + 5 {
            t.insert(key(i), &Solution::default());
        }
        // Full: the later ones went round the two unseeded places, and
        // every seed is still there.
        assert_eq!(t.len(), CAPACITY);
        assert_eq!(t.entries.iter().filter(|e| e.seeded).count(), seeds);
        assert!(t.nearest(&key(seeds + 4), 0.01).is_some());
        assert!(t.nearest(&key(seeds + 3), 0.01).is_some());
        assert!(t.nearest(&key(seeds + 2), 0.01).is_none());
        assert!(t.nearest(&key(0), 0.01).is_some());
        // A template very close to a seed replaces it.
        let near = key_of(false, &state([0.0, 0.0, 0.0], 0.0), [1.02, 0.0, 0.0]).unwrap();
        t.insert(near, &Solution::default());
        assert_eq!(t.entries.iter().filter(|e| e.seeded).count(), seeds - 1);
    }

    #[test]
    fn a_route_problem_s_key_does_not_depend_on_the_goal_s_heading() {
        let rest = state([0.0, 0.0, 0.0], 0.0);
        let mut t = Templates::default();
        t.insert(
            key_of(true, &rest, [1.5, 0.5, 0.0]).unwrap(),
            &Solution::default(),
        );
        let turned = key_of(true, &rest, [1.5, 0.5, 2.5]).unwrap();
        assert_eq!(t.nearest(&turned, 0.01), Some(0));
        // The terminal cost weighs the heading: there it is part of the key.
        let mut t = Templates::default();
        t.insert(
            key_of(false, &rest, [1.5, 0.5, 0.0]).unwrap(),
            &Solution::default(),
        );
        assert!(t
            .nearest(&key_of(false, &rest, [1.5, 0.5, 2.5]).unwrap(), 1.0)
            .is_none());
    }

    #[test]
    fn the_seeded_goals_cover_the_area_ahead_within_the_template_tolerance() {
        let goals = seed_goals(&TemplateTuning::default());
        for i in 0..=50 {
            for j in -40..=40 {
                let (x, y) = (0.5 + 0.05 * f64::from(i), 0.05 * f64::from(j));
                if x.hypot(y) < 1.0 {
                    continue;
                }
                let nearest = goals
                    .iter()
                    .map(|g| (g[0] - x).hypot(g[1] - y))
                    .fold(f64::INFINITY, f64::min);
                assert!(nearest <= 0.36, "({x}, {y}) is {nearest} m from a seed");
            }
        }
    }

    #[test]
    fn the_buffers_are_allocated_at_the_first_insert_and_reused_after() {
        let solution = |v: f64| Solution {
            x: vec![v; 6],
            lambda: vec![-v; 4],
            z_lower: vec![v; 6],
            z_upper: vec![v; 6],
        };
        let mut t = Templates::default();
        assert_eq!(t.counts(), (0, 0));
        // Goals 0.5 m apart along x, ahead of the robot: none replaces another.
        let key = |i: usize| {
            let goal = [1.0 + 0.5 * i as f64, 0.0, 0.0];
            key_of(false, &state([0.0, 0.0, 0.0], 0.0), goal).unwrap()
        };
        t.insert(key(0), &solution(0.0));
        assert_eq!(t.counts(), (1, CAPACITY));
        let first = t.entries[0].solution.x.as_ptr();
        for i in 1..CAPACITY + 3 {
            t.insert(key(i), &solution(i as f64));
        }
        // Full, the oldest went first, and no buffer was added: the
        // first one now holds a later template.
        assert_eq!(t.counts(), (CAPACITY, CAPACITY));
        assert_eq!(t.entries.front().unwrap().solution.x[0], 3.0);
        let newest = &t.entries.back().unwrap().solution;
        assert_eq!(newest.x, vec![(CAPACITY + 2) as f64; 6]);
        assert_eq!(newest.lambda, vec![-((CAPACITY + 2) as f64); 4]);
        assert!(t.entries.iter().any(|e| e.solution.x.as_ptr() == first));
        // Off frees them.
        t.set_enabled(false);
        assert_eq!(t.counts(), (0, 0));
    }

    #[test]
    fn moving_a_solution_moves_its_poses_and_turns_the_position_multipliers() {
        let n = 2;
        let len = x_index(n) + NX;
        let mut sol = Solution {
            x: vec![0.0; len],
            lambda: vec![0.0; NX * n],
            z_lower: vec![0.0; len],
            z_upper: vec![0.0; len],
        };
        let i = x_index(1);
        sol.x[i + ix::X] = 1.0;
        sol.x[i + ix::Y] = 0.0;
        sol.x[i + ix::THETA] = 0.1;
        sol.x[i + ix::V] = 0.2;
        sol.lambda[ix::X] = 3.0;
        sol.lambda[ix::PHI] = 4.0;
        move_solution(
            &mut sol,
            [0.0, 0.0, 0.0],
            [5.0, 5.0, std::f64::consts::FRAC_PI_2],
            n,
        );
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(sol.x[i + ix::X], 5.0) && close(sol.x[i + ix::Y], 6.0));
        assert!(close(
            sol.x[i + ix::THETA],
            0.1 + std::f64::consts::FRAC_PI_2
        ));
        assert!(close(sol.x[i + ix::V], 0.2));
        assert!(close(sol.lambda[ix::X], 0.0) && close(sol.lambda[ix::Y], 3.0));
        assert!(close(sol.lambda[ix::PHI], 4.0));
    }
}
