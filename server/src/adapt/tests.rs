//! The friction estimator's tests: synthetic pushes by the model, observed
//! through pose noise as the service observes a robot.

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
    let mut previous: Option<(freepush_model::Observation, freepush_model::ContactEstimate)> = None;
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
        let mut e = FrictionEstimator::new(exact(), FrictionTuning::default(), &nominal, DT, 1);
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
                let states = observed_push(&model(truth), 250, (0.002, 0.5f64.to_radians()), seed);
                let mut e =
                    FrictionEstimator::new(settings(), FrictionTuning::default(), &nominal, DT, 1);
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
    let mut e = FrictionEstimator::new(exact(), FrictionTuning::default(), &nominal, DT, 4);
    let u = run(&mut e, &states);
    assert!(u.fitted);
    assert_eq!(u.mu, 0.8, "clamped to max_scale × mu");
}

#[test]
fn does_not_move_on_uninformative_periods() {
    let nominal = model(0.4);
    let mut e = FrictionEstimator::new(settings(), FrictionTuning::default(), &nominal, DT, 1);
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
    let mut e = FrictionEstimator::new(s, FrictionTuning::default(), &nominal, DT, 1);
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
        (s.min_samples..s.min_samples + FrictionTuning::default().min_segment).contains(&first),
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
    let mut e = FrictionEstimator::new(settings(), FrictionTuning::default(), &nominal, DT, 1);
    let fits: usize = states
        .iter()
        .map(|x| usize::from(e.observe(x).fitted))
        .sum();
    assert!(fits > 150, "{fits} fits");
}

#[test]
fn segments_shorter_than_min_segment_are_not_fitted() {
    // The same push, cut into segments of 4 periods: fitted with the
    // default shortest segment (3), never with 5.
    let nominal = model(0.4);
    let states = observed_push(&model(0.6), 120, (0.0, 0.0), 1);
    let s = AdaptationSettings {
        segment: 4,
        ..exact()
    };
    let fitted = |min_segment| {
        let tuning = FrictionTuning {
            min_segment,
            ..FrictionTuning::default()
        };
        let mut e = FrictionEstimator::new(s, tuning, &nominal, DT, 1);
        states.iter().any(|x| e.observe(x).fitted)
    };
    assert!(fitted(3));
    assert!(!fitted(5));
}
