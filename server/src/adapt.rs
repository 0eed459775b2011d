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
use freepush_model::contact::wrap_angle;
use freepush_model::state::ix;
use freepush_model::{Control, Model, ObjectParams, State};

/// Largest distance, m, between the measured robot position and where its
/// measured velocities carry it over one period for the period to count
/// as one: about five standard deviations of the difference of two poses
/// with 2 mm of noise, and less than a period's travel at 0.15 m/s.
const CONTINUITY_POSITION: f64 = 0.015;
/// The same for the heading, rad (about 5°: 0.5° of noise on each pose).
const CONTINUITY_HEADING: f64 = 0.09;
/// Gauss–Newton iterations on a segment's start offsets before its slope
/// in μ is taken.
const OFFSET_ITERATIONS: usize = 2;
/// A segment's linearisation is refreshed when the estimate has moved
/// this fraction of `object.mu` away from where it was made.
const RELINEARISE: f64 = 0.02;
/// Shortest rollout segment that is fitted, periods: with its start's
/// four offsets free, fewer leave nothing to tell μ by.
const MIN_SEGMENT: usize = 3;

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
    pub fn new(settings: AdaptationSettings, model: &Model, dt: f64, substeps: usize) -> Self {
        Self {
            settings,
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
            <= CONTINUITY_POSITION
            && wrap_angle(next[ix::THETA] - to[ix::THETA]).abs() <= CONTINUITY_HEADING;
        moved_as_measured.then_some(control)
    }

    /// Whether a segment is fitted: closed and long enough.
    fn fits(segment: &Segment) -> bool {
        segment.closed && segment.samples.len() >= MIN_SEGMENT
    }

    /// Informative periods in segments that are fitted.
    fn usable(&self) -> usize {
        self.segments
            .iter()
            .filter(|s| Self::fits(s))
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
        for pass in 0..=OFFSET_ITERATIONS {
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
            if pass < OFFSET_ITERATIONS {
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
            if Self::fits(&self.segments[k]) && self.segments[k].linear.is_none() {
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
            if away > RELINEARISE * mu0 {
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
mod tests {
    use super::*;
    use freepush_model::RobotParams;

    /// A small deterministic normal generator (xorshift and Box–Muller).
    struct Noise(u64);

    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }

        fn normal(&mut self) -> f64 {
            let (u1, u2) = (self.uniform().max(1e-300), self.uniform());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    fn model(mu: f64) -> Model {
        Model::new(
            RobotParams::default(),
            ObjectParams {
                mu,
                ..ObjectParams::default()
            },
        )
    }

    const DT: f64 = 0.1;

    /// Measured states of a push by the model at `truth`, observed as the
    /// service observes a robot: robot and box poses with `sigma_m` /
    /// `sigma_rad` of noise, exact odometry, and the contact rates a
    /// filtered difference of the poses ([`Model::estimate`]). The robot
    /// speeds up to 0.2 m/s and weaves, and the box starts off-centre.
    fn observed_push(truth: &Model, periods: usize, sigma: (f64, f64), seed: u64) -> Vec<State> {
        let mut noise = Noise(seed);
        let mut x: State = [0.0, 0.0, 0.0, 0.05, 0.0, 0.1, 0.0, 0.0, 0.0];
        let mut previous: Option<(freepush_model::Observation, freepush_model::ContactEstimate)> =
            None;
        let mut out = Vec::new();
        for k in 0..periods {
            let (robot, object) = truth.poses(&x);
            let mut jitter = |p: [f64; 3]| {
                [
                    p[0] + sigma.0 * noise.normal(),
                    p[1] + sigma.0 * noise.normal(),
                    p[2] + sigma.1 * noise.normal(),
                ]
            };
            let obs = freepush_model::Observation {
                time: k as f64 * DT,
                robot: jitter(robot),
                v: x[ix::V],
                omega: x[ix::OMEGA],
                object: jitter(object),
                object_twist: None,
            };
            let e = truth.estimate(&obs, previous.as_ref().map(|(o, e)| (o, e)));
            out.push(e.state);
            previous = Some((obs, e));
            let t = k as f64 * DT;
            let v = (0.05 + 0.3 * t).min(0.15 + 0.05 * (2.1 * t).sin());
            let omega = 0.4 * (2.0 * t).sin();
            x = truth.track_velocity(&x, v, omega, DT, 4);
        }
        out
    }

    fn settings() -> AdaptationSettings {
        AdaptationSettings {
            enabled: true,
            ..AdaptationSettings::default()
        }
    }

    fn run(estimator: &mut FrictionEstimator, states: &[State]) -> Update {
        let mut last = Update {
            mu: estimator.mu(),
            fitted: false,
        };
        for s in states {
            last = estimator.observe(s);
        }
        last
    }

    /// Settings that trust the data: observations without noise.
    fn exact() -> AdaptationSettings {
        AdaptationSettings {
            noise_m: 1e-5,
            ..settings()
        }
    }

    #[test]
    fn recovers_a_different_mu_from_exact_observations() {
        let nominal = model(0.4);
        for truth in [0.3, 0.5, 0.7] {
            let states = observed_push(&model(truth), 250, (0.0, 0.0), 1);
            let mut e = FrictionEstimator::new(exact(), &nominal, DT, 1);
            let u = run(&mut e, &states);
            assert!(u.fitted, "{truth}: {} samples", e.samples());
            assert!(
                (u.mu - truth).abs() < 0.03 * truth,
                "true {truth}, estimated {}",
                u.mu
            );
        }
    }

    #[test]
    fn moves_towards_the_true_mu_through_pose_noise() {
        // With 2 mm / 0.5° of pose noise a 10 s window pins μ to about
        // ±25 % (pushing hardly depends on μ: friction balances the push
        // whatever its scale, and only the box's transients show it), as
        // much as the prior, so the estimate goes part of the way, and not
        // on every run: over six noise draws, on average.
        let nominal = model(0.4);
        for truth in [0.25, 0.6] {
            let estimates: Vec<f64> = (1..=6)
                .map(|seed| {
                    let states =
                        observed_push(&model(truth), 250, (0.002, 0.5f64.to_radians()), seed);
                    let mut e = FrictionEstimator::new(settings(), &nominal, DT, 1);
                    let u = run(&mut e, &states);
                    assert!(u.fitted);
                    u.mu
                })
                .collect();
            let mean = estimates.iter().sum::<f64>() / estimates.len() as f64;
            let moved = (mean - 0.4) / (truth - 0.4);
            assert!(
                (0.25..1.2).contains(&moved),
                "true {truth}: {estimates:.3?}, mean moved {moved:.2} of the way"
            );
        }
    }

    #[test]
    fn stays_inside_its_range() {
        let nominal = model(0.4);
        let states = observed_push(&model(1.2), 250, (0.0, 0.0), 1);
        // Four RK4 steps a period: at μ = 1.2 one step of 0.1 s is too
        // coarse for the box's time constant to be told apart.
        let mut e = FrictionEstimator::new(exact(), &nominal, DT, 4);
        let u = run(&mut e, &states);
        assert!(u.fitted);
        assert_eq!(u.mu, 0.8, "clamped to max_scale × mu");
    }

    #[test]
    fn does_not_move_on_uninformative_periods() {
        let nominal = model(0.4);
        let mut e = FrictionEstimator::new(settings(), &nominal, DT, 1);
        // Robot and box at rest.
        let rest: State = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0];
        let u = run(&mut e, &vec![rest; 100]);
        assert_eq!((u.mu, u.fitted, e.samples()), (0.4, false, 0));
        // A moving push whose contact point is beyond the face's end (the
        // box has slid off): nothing is kept.
        let off: Vec<State> = observed_push(&model(0.7), 60, (0.0, 0.0), 1)
            .into_iter()
            .map(|mut x| {
                x[ix::D] = 0.4;
                x
            })
            .collect();
        let u = run(&mut e, &off);
        assert_eq!((u.mu, u.fitted, e.samples()), (0.4, false, 0));
        // Two periods of three missing once the robot is at speed: it is
        // never where its velocities lead, so no period counts.
        e.reset();
        let gappy: Vec<State> = observed_push(&model(0.7), 120, (0.0, 0.0), 1)
            .into_iter()
            .skip(10)
            .step_by(3)
            .collect();
        let u = run(&mut e, &gappy);
        assert_eq!((u.mu, u.fitted, e.samples()), (0.4, false, 0));
    }

    #[test]
    fn waits_for_enough_samples_and_resets_to_the_configured_mu() {
        let nominal = model(0.4);
        let s = settings();
        let states = observed_push(&model(0.6), 120, (0.0, 0.0), 1);
        let mut e = FrictionEstimator::new(s, &nominal, DT, 1);
        let mut first_fit = None;
        for (k, x) in states.iter().enumerate() {
            let u = e.observe(x);
            if !u.fitted {
                assert_eq!(u.mu, 0.4, "period {k}");
            } else if first_fit.is_none() {
                first_fit = Some(e.samples());
            }
        }
        // The first fit comes once min_samples periods are in segments long
        // enough to fit (a short one at the end does not count yet).
        let first = first_fit.expect("fitted");
        assert!(
            (s.min_samples..s.min_samples + MIN_SEGMENT).contains(&first),
            "{first}"
        );
        assert!(e.samples() <= s.window);
        e.reset();
        assert_eq!((e.mu(), e.samples()), (0.4, 0));
    }

    #[test]
    fn a_long_push_is_fitted_on_most_of_its_steps() {
        // What a fit costs is a benchmark figure (docs/decisions/friction-adaptation.md),
        // not a test's: this checks that a
        // long noisy push keeps the estimator fitting, step after step.
        let nominal = model(0.4);
        let states = observed_push(&model(0.5), 300, (0.002, 0.5f64.to_radians()), 3);
        let mut e = FrictionEstimator::new(settings(), &nominal, DT, 1);
        let fits: usize = states
            .iter()
            .map(|x| usize::from(e.observe(x).fitted))
            .sum();
        assert!(fits > 150, "{fits} fits");
    }
}
