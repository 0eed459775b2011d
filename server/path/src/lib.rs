//! Box paths (docs/model.md section 7): a polyline of box positions with a
//! desired speed, and the geometry that the controller, the service and
//! the clients share: arc length, the nearest point (lateral error), the
//! progress along the path, and the reference shapes of the benchmarks.
//! Pure geometry: no model, no solver, no physics engine; a crate of its
//! own so that the configuration and the client library carry nothing
//! else with it. (The controller's route planner, which draws paths for
//! pose goals, is the server's: `freepush_server::controller::route`.)

use freepush_model::ParamError;

/// Most waypoints a path may have. A path reaches the solver workers once
/// per change and is scanned (windowed) on every observation; 1000 points
/// at the reference shapes' 5 cm spacing are a 50 m route.
pub const MAX_PATH_POINTS: usize = 1000;
/// Shortest segment, m: consecutive waypoints closer than this are refused
/// (a zero-length segment has no direction).
pub const MIN_SEGMENT: f64 = 1e-6;
/// Desired box speed along a path when a request leaves it unset, m/s:
/// half the default robot speed limit, so the box can catch up with the
/// reference after a lag.
pub const DEFAULT_PATH_SPEED: f64 = 0.15;
/// Waypoint spacing of the reference shapes, m (chord error under 0.4 mm
/// on a 1 m radius).
pub const SHAPE_SPACING: f64 = 0.05;

/// What happens at the end of a path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PathFinish {
    /// Stop and report the goal reached, as for a pose goal.
    #[default]
    Stop,
    /// Keep solving towards the last waypoint.
    Hold,
}

/// A checked path: at least two waypoints, no zero-length segment.
///
/// It (de)serialises whole, derived arc lengths included, so that a
/// checked path crosses a process boundary as itself (the server's front
/// to its solver workers). Deserialising checks nothing: paths from users
/// are made by [`BoxPath::new`] (through `freepush-config`'s conversion).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxPath {
    points: Vec<[f64; 2]>,
    /// Heading of the last waypoint, if given.
    end_theta: Option<f64>,
    speed: f64,
    finish: PathFinish,
    /// Arc length at each waypoint.
    cum: Vec<f64>,
}

/// The nearest point of a path to a position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Arc length of the nearest point, m.
    pub s: f64,
    /// Distance to it, m.
    pub distance: f64,
}

/// The tightest bend of a path ([`BoxPath::tightest_bend`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bend {
    /// Arc length along the path, m.
    pub at: f64,
    /// |curvature| there, 1/m.
    pub curvature: f64,
}

impl BoxPath {
    /// Checks and builds a path. Field names are relative to the `Path`
    /// message (`points[3]`, `speed`).
    pub fn new(
        points: Vec<[f64; 2]>,
        end_theta: Option<f64>,
        speed: f64,
        finish: PathFinish,
    ) -> Result<Self, ParamError> {
        if points.len() < 2 || points.len() > MAX_PATH_POINTS {
            return Err(ParamError::new(
                "points",
                format!(
                    "must have between 2 and {MAX_PATH_POINTS} waypoints, got {}",
                    points.len()
                ),
            ));
        }
        if !(speed.is_finite() && speed > 0.0) {
            return Err(ParamError::new(
                "speed",
                format!("must be finite and > 0, got {speed}"),
            ));
        }
        let mut cum = Vec::with_capacity(points.len());
        cum.push(0.0);
        for i in 1..points.len() {
            let (a, b) = (points[i - 1], points[i]);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            if len.is_nan() || len < MIN_SEGMENT {
                return Err(ParamError::new(
                    format!("points[{i}]"),
                    format!(
                        "is {len:e} m from the previous waypoint: segments must be at least \
                         {MIN_SEGMENT:e} m long"
                    ),
                ));
            }
            cum.push(cum[i - 1] + len);
        }
        Ok(Self {
            points,
            end_theta,
            speed,
            finish,
            cum,
        })
    }

    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    pub fn end_theta(&self) -> Option<f64> {
        self.end_theta
    }

    /// Desired box speed along the path, m/s.
    pub fn speed(&self) -> f64 {
        self.speed
    }

    pub fn finish(&self) -> PathFinish {
        self.finish
    }

    /// Total arc length, m.
    pub fn length(&self) -> f64 {
        *self.cum.last().expect("at least two points")
    }

    /// The last waypoint as a pose goal `[x, y, θ]`: its heading if given,
    /// else the direction of the last segment.
    pub fn end_goal(&self) -> [f64; 3] {
        let n = self.points.len();
        let (a, b) = (self.points[n - 2], self.points[n - 1]);
        let theta = self
            .end_theta
            .unwrap_or_else(|| (b[1] - a[1]).atan2(b[0] - a[0]));
        [b[0], b[1], theta]
    }

    /// The segment `i` (from point i to i+1) that arc length `s`, clamped
    /// to the path, lies on: `cum[i] ≤ s ≤ cum[i+1]`; and the clamped `s`.
    fn segment_at(&self, s: f64) -> (usize, f64) {
        let s = s.clamp(0.0, self.length());
        let i = self
            .cum
            .partition_point(|&c| c <= s)
            .clamp(1, self.points.len() - 1)
            - 1;
        (i, s)
    }

    /// The point at arc length `s`, clamped to the path.
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        let (i, s) = self.segment_at(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let t = (s - self.cum[i]) / (self.cum[i + 1] - self.cum[i]);
        [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
    }

    /// Direction of the path at arc length `s` (of the segment it is on).
    pub fn heading_at(&self, s: f64) -> f64 {
        let (i, _) = self.segment_at(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        (b[1] - a[1]).atan2(b[0] - a[0])
    }

    /// The path's curvature at arc length `s`, judged over `window` m,
    /// 1/m, left positive: the turn from the segment at `s − window/2` to
    /// the one at `s + window/2`, over the arc length between their
    /// middles (so a sampled arc gives its own curvature, and a corner
    /// between straight segments that of the arc through their middles).
    pub fn curvature_at(&self, s: f64, window: f64) -> f64 {
        let (i, _) = self.segment_at(s - window / 2.0);
        let (j, _) = self.segment_at(s + window / 2.0);
        if i == j {
            return 0.0;
        }
        let middle = |k: usize| 0.5 * (self.cum[k] + self.cum[k + 1]);
        let heading = |k: usize| {
            let (a, b) = (self.points[k], self.points[k + 1]);
            (b[1] - a[1]).atan2(b[0] - a[0])
        };
        freepush_model::contact::wrap_angle(heading(j) - heading(i)) / (middle(j) - middle(i))
    }

    /// Where the path bends tightest, its curvature judged over `window`
    /// m ([`BoxPath::curvature_at`]), looked for every [`SHAPE_SPACING`] / 2.
    pub fn tightest_bend(&self, window: f64) -> Bend {
        let step = SHAPE_SPACING / 2.0;
        let n = (self.length() / step).ceil() as usize;
        (0..=n)
            .map(|i| {
                let at = (i as f64 * step).min(self.length());
                Bend {
                    at,
                    curvature: self.curvature_at(at, window).abs(),
                }
            })
            .fold(
                Bend {
                    at: 0.0,
                    curvature: 0.0,
                },
                |a, b| if b.curvature > a.curvature { b } else { a },
            )
    }

    /// The nearest point of the whole path to `p`.
    pub fn nearest(&self, p: [f64; 2]) -> Projection {
        self.nearest_in(p, 0.0, self.length())
    }

    /// The nearest point to `p` among those with arc length in
    /// `[from, to]` (clamped to the path).
    pub fn nearest_in(&self, p: [f64; 2], from: f64, to: f64) -> Projection {
        let (from, to) = (from.max(0.0), to.min(self.length()).max(from.max(0.0)));
        let first = self.cum.partition_point(|&c| c <= from).saturating_sub(1);
        let mut best = Projection {
            s: from,
            distance: f64::INFINITY,
        };
        for i in first..self.points.len() - 1 {
            if self.cum[i] > to {
                break;
            }
            let (a, b) = (self.points[i], self.points[i + 1]);
            let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
            let len = self.cum[i + 1] - self.cum[i];
            let t = ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / (len * len);
            let s = (self.cum[i] + t.clamp(0.0, 1.0) * len).clamp(from, to);
            let q = self.point_at(s);
            let distance = (p[0] - q[0]).hypot(p[1] - q[1]);
            if distance < best.distance {
                best = Projection { s, distance };
            }
        }
        best
    }

    /// A polyline through `start` (a pose `[x, y, θ]`) along arcs:
    /// `(curvature, length)` pieces, curvature positive to the left (0 is
    /// straight), sampled every [`SHAPE_SPACING`] or finer.
    pub fn along_arcs(start: [f64; 3], pieces: &[(f64, f64)]) -> Vec<[f64; 2]> {
        let [mut x, mut y, mut th] = start;
        let mut out = vec![[x, y]];
        for &(kappa, length) in pieces {
            let n = (length / SHAPE_SPACING).ceil().max(1.0) as usize;
            let ds = length / n as f64;
            for _ in 0..n {
                if kappa == 0.0 {
                    x += ds * th.cos();
                    y += ds * th.sin();
                } else {
                    let th1 = th + kappa * ds;
                    x += (th1.sin() - th.sin()) / kappa;
                    y -= (th1.cos() - th.cos()) / kappa;
                    th = th1;
                }
                out.push([x, y]);
            }
        }
        out
    }
}

/// The reference path shapes of the benchmarks (paper Fig. 10), from a
/// box pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// Two opposite arcs of radius 1.0 m, left then right, 3 m in all.
    SCurve,
    /// A quarter circle of radius 1.5 m to the left.
    QuarterCircle,
}

impl Shape {
    pub const ALL: [Shape; 2] = [Shape::SCurve, Shape::QuarterCircle];

    /// The command-line name (`s-curve`).
    pub fn name(self) -> &'static str {
        match self {
            Shape::SCurve => "s-curve",
            Shape::QuarterCircle => "quarter-circle",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The waypoints from the box pose `start`, heading along its x axis.
    pub fn points(self, start: [f64; 3]) -> Vec<[f64; 2]> {
        match self {
            Shape::SCurve => BoxPath::along_arcs(start, &[(1.0, 1.5), (-1.0, 1.5)]),
            Shape::QuarterCircle => {
                BoxPath::along_arcs(start, &[(1.0 / 1.5, 1.5 * std::f64::consts::FRAC_PI_2)])
            }
        }
    }
}

/// Where a box is along a path: progress never goes back, and moves on
/// through the nearest point within a window ahead of it (so a path that
/// passes near itself does not make progress jump).
#[derive(Debug, Clone, PartialEq)]
pub struct PathTracker {
    progress: Option<f64>,
}

/// Arc length ahead of the progress so far in which the next nearest
/// point is looked for, m: many control periods of box travel.
pub const PROGRESS_WINDOW: f64 = 1.0;

/// The box's situation on a path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathStatus {
    /// Arc length done, m.
    pub progress: f64,
    /// Arc length left, m.
    pub remaining: f64,
    /// Distance from the box centre to the nearest point of the path, m.
    pub lateral_error: f64,
    /// Distance from the box centre to the last waypoint, m.
    pub end_distance: f64,
}

impl PathStatus {
    /// Whether a box here has finished the path, within `tolerance`.
    pub fn at_end(&self, tolerance: f64) -> bool {
        self.end_distance <= tolerance && self.remaining <= tolerance
    }
}

impl Default for PathTracker {
    fn default() -> Self {
        Self::new()
    }
}

impl PathTracker {
    pub fn new() -> Self {
        Self { progress: None }
    }

    /// Updates the progress with the box position `p`.
    pub fn observe(&mut self, path: &BoxPath, p: [f64; 2]) -> PathStatus {
        let s = match self.progress {
            None => path.nearest(p).s,
            Some(done) => path.nearest_in(p, done, done + PROGRESS_WINDOW).s.max(done),
        };
        self.progress = Some(s);
        let end = path.end_goal();
        PathStatus {
            progress: s,
            remaining: path.length() - s,
            lateral_error: path.nearest(p).distance,
            end_distance: (p[0] - end[0]).hypot(p[1] - end[1]),
        }
    }
}

/// RMSE and maximum of the lateral errors of a run's steps, m (`None` for
/// a run without any: not a path run).
pub fn lateral_error_summary(errors: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    let (mut n, mut sum_sq, mut max) = (0usize, 0.0, 0.0_f64);
    for e in errors {
        n += 1;
        sum_sq += e * e;
        max = max.max(e);
    }
    (n > 0).then(|| ((sum_sq / n as f64).sqrt(), max))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> BoxPath {
        BoxPath::new(
            vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]],
            None,
            0.2,
            PathFinish::Stop,
        )
        .unwrap()
    }

    #[test]
    fn arc_length_points_and_projection() {
        let p = square();
        assert_eq!(p.length(), 2.0);
        assert_eq!(p.point_at(0.5), [0.5, 0.0]);
        assert_eq!(p.point_at(1.5), [1.0, 0.5]);
        assert_eq!(p.point_at(9.0), [1.0, 1.0]);
        assert_eq!(p.point_at(-1.0), [0.0, 0.0]);
        let q = p.nearest([0.3, -0.2]);
        assert!((q.s - 0.3).abs() < 1e-12 && (q.distance - 0.2).abs() < 1e-12);
        let q = p.nearest([1.4, 0.6]);
        assert!((q.s - 1.6).abs() < 1e-12 && (q.distance - 0.4).abs() < 1e-12);
        // Restricted to the first segment, the corner is the nearest.
        let q = p.nearest_in([1.4, 0.6], 0.0, 1.0);
        assert!((q.s - 1.0).abs() < 1e-12, "{q:?}");
        assert_eq!(p.end_goal(), [1.0, 1.0, std::f64::consts::FRAC_PI_2]);
    }
    #[test]
    fn bad_paths_name_the_field() {
        let e = BoxPath::new(vec![[0.0, 0.0]], None, 0.2, PathFinish::Stop).unwrap_err();
        assert_eq!(e.field, "points");
        let e = BoxPath::new(
            vec![[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]],
            None,
            0.2,
            PathFinish::Stop,
        )
        .unwrap_err();
        assert_eq!(e.field, "points[2]");
        let e =
            BoxPath::new(vec![[0.0, 0.0], [1.0, 0.0]], None, 0.0, PathFinish::Stop).unwrap_err();
        assert_eq!(e.field, "speed");
        let many = (0..=MAX_PATH_POINTS).map(|i| [i as f64, 0.0]).collect();
        let e = BoxPath::new(many, None, 0.2, PathFinish::Stop).unwrap_err();
        assert_eq!(e.field, "points");
    }

    #[test]
    fn reference_shapes_have_their_radius_and_length() {
        let start = [0.5, 0.0, 0.0];
        let s = BoxPath::new(Shape::SCurve.points(start), None, 0.2, PathFinish::Stop).unwrap();
        assert!((s.length() - 3.0).abs() < 1e-3, "{}", s.length());
        // Every waypoint of the first arc is 1 m from its centre (0.5, 1).
        for p in &s.points()[..=30] {
            assert!(((p[0] - 0.5).hypot(p[1] - 1.0) - 1.0).abs() < 1e-9, "{p:?}");
        }
        let q = BoxPath::new(
            Shape::QuarterCircle.points(start),
            None,
            0.2,
            PathFinish::Stop,
        )
        .unwrap();
        let end = q.end_goal();
        assert!((end[0] - 2.0).abs() < 1e-9 && (end[1] - 1.5).abs() < 1e-9);
        // The last chord's direction: half a chord's turn short of 90°.
        assert!(
            (end[2] - std::f64::consts::FRAC_PI_2).abs() < 0.02,
            "{end:?}"
        );
    }

    #[test]
    fn progress_never_goes_back_and_does_not_jump_ahead() {
        // A hairpin: out along y = 0, back along y = 0.1.
        let path = BoxPath::new(
            vec![[0.0, 0.0], [3.0, 0.0], [3.0, 0.1], [0.0, 0.1]],
            None,
            0.2,
            PathFinish::Stop,
        )
        .unwrap();
        let mut t = PathTracker::new();
        let a = t.observe(&path, [0.5, 0.03]);
        assert!((a.progress - 0.5).abs() < 1e-12, "{a:?}");
        // Nearer the return leg, but that is more than the window ahead.
        let b = t.observe(&path, [0.6, 0.09]);
        assert!((b.progress - 0.6).abs() < 1e-12, "{b:?}");
        assert!((b.lateral_error - 0.01).abs() < 1e-12, "{b:?}");
        // Pushed back: progress stays.
        let c = t.observe(&path, [0.2, 0.0]);
        assert_eq!(c.progress, b.progress);
        assert!(!c.at_end(0.05));
    }

    #[test]
    fn a_path_bends_as_tight_as_its_arcs_and_a_corner_as_the_arc_that_cuts_it() {
        let start = [0.0, 0.0, 0.0];
        let arcs = BoxPath::along_arcs(start, &[(0.0, 0.5), (2.0, 0.75), (-2.0, 0.75)]);
        let path = BoxPath::new(arcs, None, 0.15, PathFinish::Stop).unwrap();
        let bend = path.tightest_bend(0.4);
        assert!((bend.curvature - 2.0).abs() < 0.05, "{bend:?}");
        assert!(bend.at > 0.6 && bend.at < 2.0, "{bend:?}");
        // Left, then right: the sign changes.
        assert!(path.curvature_at(0.9, 0.4) > 1.9);
        assert!(path.curvature_at(1.7, 0.4) < -1.9);
        assert!(path.curvature_at(0.1, 0.4).abs() < 1e-12, "straight");
        // A right-angle corner between 0.2 m segments: π/2 over 0.2 m.
        let corner = BoxPath::new(
            vec![[0.0, 0.0], [0.2, 0.0], [0.2, 0.2]],
            None,
            0.15,
            PathFinish::Stop,
        )
        .unwrap();
        let bend = corner.tightest_bend(0.5);
        let quarter = std::f64::consts::FRAC_PI_2;
        assert!((bend.curvature - quarter / 0.2).abs() < 1e-9, "{bend:?}");
        assert!((corner.tightest_bend(0.01).curvature - quarter / 0.2).abs() < 1e-9);
    }
}
