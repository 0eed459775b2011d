//! Online friction adaptation (issue 8): an estimate of the floor friction
//! μ_g from the observed box motion, for the controller to plan with.
//!
//! The estimator keeps a sliding window of the control periods that say
//! something about friction, each a transition between two measured states
//! (the states the controller plans from). The robot's accelerations over a
//! period are read off its measured `(v, ω)` at both ends, as the velocity
//! loop applies them ([`Model::track_velocity`]), so an actuation delay does
//! not make the robot's motion wrong. Consecutive periods are grouped into
//! segments of up to [`AdaptationSettings::segment`]; the fit rolls the
//! model out over each from its first measured state and compares the box's
//! contact coordinates `(φ, d)` with the measured ones. A single period's
//! change is of the pose noise's size; over a segment the friction's effect
//! adds up. Each segment's start (`φ, d` and their rates, which are
//! filtered differences of noisy poses) is fitted with it, so that wrong
//! initial rates do not pass for friction.
//!
//! The estimate is the maximum a posteriori μ: the segments' least-squares
//! costs, each linearised in μ by Gauss–Newton with difference quotients
//! (refreshed when the estimate has moved away), plus a Gaussian prior at
//! `object.mu`, clamped to `[min_scale, max_scale] × object.mu`. The prior
//! is needed: in steady pushing the box's motion hardly depends on μ (the
//! friction balances the push whatever its scale, as in quasi-static
//! pushing), only its transients show it, and with 2 mm / 0.5° of pose
//! noise a 10 s window pins μ to about ±25 %. A segment is linearised once
//! when it is complete, and at most one stale one is refreshed per step,
//! which keeps a step's cost to tens of microseconds.
//!
//! Only μ is estimated, not the sigmoid's steepness k: at the speeds of
//! pushing, `k v / 2` is below about 0.5 and `tanh(k v / 2) ≈ k v / 2`, so
//! the friction force depends on the product `μ k` alone and the two are not
//! separable from the motion; the scale on μ is that product's.
//!
//! A period is skipped when it says nothing or something false: the robot
//! or the box (nearly) at rest, the contact point beyond the face's ends (the
//! box has slid off), or the measured robot pose not where its measured
//! velocities lead (a period missing in between, as when the service skips
//! steps on lost contact or drops observations).
//!
//! This module knows the model, nothing of the solver or the service.

use std::collections::VecDeque;

use freepush_config::adapt::AdaptationSettings;
use freepush_config::mpc::check_count;
use freepush_model::contact::wrap_angle;
use freepush_model::params::check_range;
use freepush_model::state::ix;
use freepush_model::ParamError;
use freepush_model::{Control, Model, ObjectParams, State};
use serde::{Deserialize, Serialize};

/// The friction estimator's own numbers (not user settings: they follow
/// from the sensing the realistic rows model and from the fit's algebra),
/// a family of [`crate::controller::ControllerTuning`] (`tuning.friction`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrictionTuning {
    /// Largest distance, m, between the measured robot position and where
    /// its measured velocities carry it over one period for the period to
    /// count as one: about five standard deviations of the difference of
    /// two poses with 2 mm of noise (5 · √2 · 2 mm = 14 mm), and less than
    /// a period's travel at 0.15 m/s. Default 0.015.
    pub continuity_position: f64,
    /// The same for the heading, rad: 5 · √2 · 0.5° of noise on each pose
    /// is about 3.5°, rounded up to about 5° for the robot's own turn-rate
    /// lag. Default 0.09.
    pub continuity_heading: f64,
    /// Gauss–Newton iterations on a segment's start offsets (φ, d and
    /// their rates) before its slope in μ is taken: the measured rates are
    /// filtered differences that lag, and one iteration from them leaves
    /// the offsets' own nonlinearity in the slope. Default 2.
    pub offset_iterations: usize,
    /// A segment's linearisation is refreshed when the estimate has moved
    /// this fraction of `object.mu` away from where it was made: well
    /// inside the ±25 % a 10 s window pins μ to, so a stale slope moves
    /// the estimate by less than its own spread. Default 0.02.
    pub relinearise: f64,
    /// Shortest rollout segment that is fitted, periods: a segment has
    /// five unknowns (its start's four offsets and μ) and each period two
    /// residuals (φ, d), so three periods are the fewest that leave
    /// anything to tell μ by. Default 3.
    pub min_segment: usize,
}

impl Default for FrictionTuning {
    fn default() -> Self {
        Self {
            continuity_position: 0.015,
            continuity_heading: 0.09,
            offset_iterations: 2,
            relinearise: 0.02,
            min_segment: 3,
        }
    }
}

impl FrictionTuning {
    /// Checks every field's range, naming it `tuning.friction.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range(
            "tuning.friction.continuity_position",
            self.continuity_position,
            0.0,
            10.0,
        )?;
        check_range(
            "tuning.friction.continuity_heading",
            self.continuity_heading,
            0.0,
            std::f64::consts::PI,
        )?;
        check_count(
            "tuning.friction.offset_iterations",
            self.offset_iterations,
            0,
            100,
        )?;
        check_range("tuning.friction.relinearise", self.relinearise, 0.0, 10.0)?;
        check_count("tuning.friction.min_segment", self.min_segment, 3, 1000)
    }
}

/// One informative control period.
#[derive(Debug, Clone, Copy)]
struct Sample {
    from: State,
    control: Control,
    to: State,
}

/// Consecutive informative periods the model is rolled out over from the
/// first one's measured state.
#[derive(Debug, Clone, Default)]
struct Segment {
    samples: Vec<Sample>,
    /// No period will be added: it is full, or the chain broke after it.
    closed: bool,
    /// Its share of the cost, linearised in μ.
    linear: Option<Linear>,
}

/// A segment's cost `c(μ) ≈ c(μ_l) + g (μ - μ_l) + S (μ - μ_l)² / 2`
/// (halved, with the start's offsets eliminated).
#[derive(Debug, Clone, Copy)]
struct Linear {
    mu: f64,
    gradient: f64,
    schur: f64,
}

/// The friction estimator of one controller.
#[derive(Debug, Clone)]
pub struct FrictionEstimator {
    settings: AdaptationSettings,
    tuning: FrictionTuning,
    /// The controller's model at `object.mu`.
    nominal: Model,
    dt: f64,
    substeps: usize,
    segments: VecDeque<Segment>,
    /// The last state observed and whether it ended a stored period.
    last: Option<(State, bool)>,
    mu: f64,
}

/// What one observation did to the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Update {
    /// μ_g the controller should plan with now.
    pub mu: f64,
    /// Whether the window held enough periods to fit (otherwise `mu` is
    /// the previous estimate).
    pub fitted: bool,
}

impl FrictionEstimator {
    /// An estimator for a controller whose model is `model`, stepping `dt`
    /// with `substeps` RK4 steps per period.
    pub fn new(
        settings: AdaptationSettings,
        tuning: FrictionTuning,
        model: &Model,
        dt: f64,
        substeps: usize,
    ) -> Self {
        Self {
            settings,
            tuning,
            nominal: *model,
            dt,
            substeps: substeps.max(1),
            segments: VecDeque::new(),
            last: None,
            mu: model.object.mu,
        }
    }

    /// The current estimate of μ_g (`object.mu` until the first fit).
    pub fn mu(&self) -> f64 {
        self.mu
    }

    /// Informative periods in the window.
    pub fn samples(&self) -> usize {
        self.segments.iter().map(|s| s.samples.len()).sum()
    }

    /// Forgets everything observed (a new box): the estimate is
    /// `object.mu` again.
    pub fn reset(&mut self) {
        self.segments.clear();
        self.last = None;
        self.mu = self.nominal.object.mu;
    }

    /// Takes the state measured one period after the last one, and refits
    /// when the window holds enough informative periods.
    pub fn observe(&mut self, state: &State) -> Update {
        let last = self.last.replace((*state, false));
        let sample = last.and_then(|(from, ended)| {
            self.informative(&from, state).map(|control| {
                (
                    Sample {
                        from,
                        control,
                        to: *state,
                    },
                    ended,
                )
            })
        });
        match sample {
            Some((sample, continues)) => {
                match self.segments.back_mut() {
                    Some(seg) if continues && !seg.closed => seg.samples.push(sample),
                    _ => {
                        if let Some(seg) = self.segments.back_mut() {
                            seg.closed = true;
                        }
                        self.segments.push_back(Segment {
                            samples: vec![sample],
                            ..Segment::default()
                        });
                    }
                }
                let seg = self.segments.back_mut().expect("just pushed");
                seg.closed = seg.samples.len() >= self.settings.segment;
                self.last = Some((*state, true));
            }
            None => {
                if let Some(seg) = self.segments.back_mut() {
                    seg.closed = true;
                }
            }
        }
        while self.samples() > self.settings.window {
            self.segments.pop_front();
        }
        let fitted = self.usable() >= self.settings.min_samples;
        if fitted {
            self.mu = self.fit();
        }
        Update {
            mu: self.mu,
            fitted,
        }
    }

    /// The robot's accelerations over `from → to` when the period is
    /// informative, `None` when it is to be skipped.
    fn informative(&self, from: &State, to: &State) -> Option<Control> {
        let model = &self.nominal;
        let dt = self.dt;
        let half_face = model.object.width / 2.0;
        let min_speed = self.settings.min_speed;
        for x in [from, to] {
            let vo = model.object_velocity(x);
            if x[ix::D].abs() > half_face
                || x[ix::V] < min_speed
                || vo[0].hypot(vo[1]) < min_speed
                || !x.iter().all(|v| v.is_finite())
            {
                return None;
            }
        }
        let control = [
            (to[ix::V] - from[ix::V]) / dt,
            (to[ix::OMEGA] - from[ix::OMEGA]) / dt,
        ];
        let next = model.rk4(from, &control, dt, self.substeps);
        let moved_as_measured = (next[ix::X] - to[ix::X]).hypot(next[ix::Y] - to[ix::Y])
            <= self.tuning.continuity_position
            && wrap_angle(next[ix::THETA] - to[ix::THETA]).abs() <= self.tuning.continuity_heading;
        moved_as_measured.then_some(control)
    }

    /// Whether a segment is fitted: closed and long enough.
    fn fits(&self, segment: &Segment) -> bool {
        segment.closed && segment.samples.len() >= self.tuning.min_segment
    }

    /// Informative periods in segments that are fitted.
    fn usable(&self) -> usize {
        self.segments
            .iter()
            .filter(|s| self.fits(s))
            .map(|s| s.samples.len())
            .sum()
    }

    /// The model at friction `mu`.
    fn model_at(&self, mu: f64) -> Model {
        Model::new(
            self.nominal.robot,
            ObjectParams {
                mu,
                ..self.nominal.object
            },
        )
    }

    /// Residuals of one segment under `model`, its start moved by
    /// `offset` (`[φ, d, φ̇, ḋ]`): the start's offsets themselves (the
    /// measured start is a measurement too), then the rolled-out contact
    /// coordinates against the measured ones after each period; `φ` as the
    /// arc `s φ` it moves the box centre by, so that both are metres.
    fn residuals(&self, model: &Model, samples: &[Sample], offset: &[f64; 4], out: &mut Vec<f64>) {
        out.clear();
        let s = model.s;
        let mut x = samples[0].from;
        for (i, o) in [ix::PHI, ix::D, ix::PHI_DOT, ix::D_DOT]
            .into_iter()
            .zip(offset)
        {
            x[i] += o;
        }
        out.push(s * offset[0]);
        out.push(offset[1]);
        for sample in samples {
            // The robot's own coordinates are measured; only the box's
            // contact coordinates are carried on.
            for i in [ix::X, ix::Y, ix::THETA, ix::V, ix::OMEGA] {
                x[i] = sample.from[i];
            }
            x = model.rk4(&x, &sample.control, self.dt, self.substeps);
            out.push(s * wrap_angle(x[ix::PHI] - sample.to[ix::PHI]));
            out.push(x[ix::D] - sample.to[ix::D]);
        }
    }

    /// A segment's cost linearised at `mu`, the start's four offsets
    /// eliminated (Gauss–Newton, difference quotients). Fitting the start
    /// keeps the pose noise in the measured rates from biasing μ upwards
    /// (a higher μ damps a wrong initial rate sooner).
    fn linearise(&self, samples: &[Sample], mu: f64) -> Linear {
        let h_mu = 1e-3 * self.nominal.object.mu;
        // Difference steps of the offsets: rad, m, rad/s, m/s.
        let h = [1e-4, 1e-4, 1e-3, 1e-3];
        let model = self.model_at(mu);
        let model_h = self.model_at(mu + h_mu);
        let (mut r, mut rp) = (Vec::new(), Vec::new());
        let mut jacobian: [Vec<f64>; 5] = Default::default();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let mut offset = [0.0; 4];
        let none = Linear {
            mu,
            gradient: 0.0,
            schur: 0.0,
        };
        // First the start's offsets at this μ (Gauss–Newton on them, which
        // the lagged measured rates need), then the cost's slope in μ there
        // with the offsets eliminated.
        for pass in 0..=self.tuning.offset_iterations {
            self.residuals(&model, samples, &offset, &mut r);
            for i in 0..4 {
                let mut o = offset;
                o[i] += h[i];
                self.residuals(&model, samples, &o, &mut rp);
                jacobian[i] = r.iter().zip(&rp).map(|(a, b)| (b - a) / h[i]).collect();
            }
            let a: [[f64; 4]; 4] =
                std::array::from_fn(|i| std::array::from_fn(|j| dot(&jacobian[i], &jacobian[j])));
            let c: [f64; 4] = std::array::from_fn(|i| dot(&jacobian[i], &r));
            // An undetermined start (no motion to speak of) says nothing.
            let Some(ac) = solve4(a, c) else {
                return none;
            };
            if pass < self.tuning.offset_iterations {
                for i in 0..4 {
                    offset[i] -= ac[i];
                }
                continue;
            }
            self.residuals(&model_h, samples, &offset, &mut rp);
            jacobian[4] = r.iter().zip(&rp).map(|(a, b)| (b - a) / h_mu).collect();
            let b: [f64; 4] = std::array::from_fn(|i| dot(&jacobian[i], &jacobian[4]));
            let Some(ab) = solve4(a, b) else {
                return none;
            };
            return Linear {
                mu,
                gradient: dot(&jacobian[4], &r) - dot(&b, &ac),
                schur: (dot(&jacobian[4], &jacobian[4]) - dot(&b, &ab)).max(0.0),
            };
        }
        none
    }

    /// The maximum a posteriori μ over the window: the segments' costs
    /// (linearised, refreshed when μ has moved away from where they were)
    /// and the prior. New segments are linearised at once, and at most one
    /// stale one per call, which bounds the cost of a step.
    fn fit(&mut self) -> f64 {
        let mu0 = self.nominal.object.mu;
        if mu0 <= 0.0 {
            return mu0;
        }
        let mu = self.mu;
        for k in 0..self.segments.len() {
            if self.fits(&self.segments[k]) && self.segments[k].linear.is_none() {
                let linear = self.linearise(&self.segments[k].samples, mu);
                self.segments[k].linear = Some(linear);
            }
        }
        let stalest = self
            .segments
            .iter()
            .enumerate()
            .filter_map(|(k, s)| s.linear.map(|l| (k, (l.mu - mu).abs())))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((k, away)) = stalest {
            if away > self.tuning.relinearise * mu0 {
                let linear = self.linearise(&self.segments[k].samples, mu);
                self.segments[k].linear = Some(linear);
            }
        }
        // The prior: μ within about prior_fraction of object.mu. In steady
        // pushing the box's motion hardly depends on μ (friction against
        // the push balances whatever its scale), so the window alone leaves
        // μ loose and pose noise would move it anywhere.
        let sigma_r2 = self.settings.noise_m * self.settings.noise_m;
        let prior = (self.settings.prior_fraction * mu0).powi(-2);
        let (mut information, mut weighted) = (prior, prior * mu0);
        for l in self.segments.iter().filter_map(|s| s.linear) {
            information += l.schur / sigma_r2;
            weighted += (l.schur * l.mu - l.gradient) / sigma_r2;
        }
        (weighted / information).clamp(self.settings.min_scale * mu0, self.settings.max_scale * mu0)
    }
}

/// Solves the 4×4 system `a x = b` by Gaussian elimination with partial
/// pivoting; `None` when `a` is (numerically) singular.
fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> Option<[f64; 4]> {
    let scale = (0..4).map(|i| a[i][i].abs()).fold(0.0, f64::max);
    if scale <= 0.0 || !scale.is_finite() {
        return None;
    }
    for col in 0..4 {
        let pivot = (col..4).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() <= 1e-12 * scale {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..4 {
            let f = a[row][col] / a[col][col];
            for k in col..4 {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 4];
    for row in (0..4).rev() {
        let tail: f64 = (row + 1..4).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - tail) / a[row][row];
    }
    Some(x)
}

#[cfg(test)]
mod tests;
