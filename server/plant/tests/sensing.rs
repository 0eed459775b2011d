//! The sensing wrapper: noise statistics, twist removal, actuation delay,
//! truth for scoring, settings.

use freepush_model::{Model, ObjectParams, Observation, RobotParams, State};
use freepush_plant::model::ModelPlant;
use freepush_plant::physics::{PhysicsPlant, PhysicsSettings};
use freepush_plant::sensing::{Sensed, SensingSettings};
use freepush_plant::Plant;

fn model_plant(start: State) -> ModelPlant {
    let model = Model::new(RobotParams::default(), ObjectParams::default());
    ModelPlant::new(model, start, 0.1)
}

fn sensed(start: State, settings: &SensingSettings) -> Sensed<ModelPlant> {
    Sensed::new(model_plant(start), settings).expect("valid settings")
}

/// The six pose errors of an observation against the truth.
fn errors(noisy: &Observation, truth: &Observation) -> [f64; 6] {
    std::array::from_fn(|i| {
        if i < 3 {
            noisy.robot[i] - truth.robot[i]
        } else {
            noisy.object[i - 3] - truth.object[i - 3]
        }
    })
}

#[test]
fn pose_noise_has_the_configured_spread_and_is_repeatable_between_steps() {
    let settings = SensingSettings {
        position_sigma_m: 0.01,
        angle_sigma_deg: 2.0,
        seed: 7,
        ..Default::default()
    };
    let sigma = [0.01, 0.01, 2f64.to_radians(), 0.01, 0.01, 2f64.to_radians()];
    // A plant at rest: the truth stays put, so every error is noise.
    let mut p = sensed([0.0; 9], &settings);
    let n = 4000;
    let mut samples = Vec::with_capacity(n);
    for _ in 0..n {
        let o = p.observe();
        assert_eq!(o, p.observe(), "observe() is repeatable between steps");
        samples.push(errors(&o, &p.truth()));
        p.step(0.0, 0.0);
    }
    for i in 0..6 {
        let mean = samples.iter().map(|e| e[i]).sum::<f64>() / n as f64;
        let var = samples.iter().map(|e| (e[i] - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let std = var.sqrt();
        // Standard error of the std is σ/√(2n) ≈ 1.1 %; of the mean σ/√n.
        assert!(
            (std / sigma[i] - 1.0).abs() < 0.05,
            "component {i}: std {std}, σ {}",
            sigma[i]
        );
        assert!(
            mean.abs() < 4.0 * sigma[i] / (n as f64).sqrt(),
            "component {i}: mean {mean}"
        );
    }
    // Independent components: robot x and object x noise uncorrelated.
    let corr = samples.iter().map(|e| e[0] * e[3]).sum::<f64>() / (n as f64 * 1e-4);
    assert!(corr.abs() < 0.1, "correlation {corr}");
    // Odometry and twist pass through.
    let (o, t) = (p.observe(), p.truth());
    assert_eq!(
        (o.v, o.omega, o.object_twist, o.time),
        (t.v, t.omega, t.object_twist, t.time)
    );
}

#[test]
fn a_seed_fixes_the_noise() {
    let s = SensingSettings {
        position_sigma_m: 0.002,
        ..Default::default()
    };
    let run = |seed: u64| {
        let mut p = sensed([0.0; 9], &SensingSettings { seed, ..s });
        (0..5)
            .map(|_| {
                p.step(0.1, 0.0);
                p.observe().object
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
    // No noise configured: the observation is the truth.
    let mut exact = sensed([0.0; 9], &SensingSettings::default());
    exact.step(0.2, 0.1);
    assert_eq!(exact.observe(), exact.truth());
}

#[test]
fn without_twist_the_observation_has_none() {
    let start = [0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut with = sensed(start, &SensingSettings::default());
    let mut without = sensed(
        start,
        &SensingSettings {
            twist: false,
            ..Default::default()
        },
    );
    for p in [&mut with, &mut without] {
        p.step(0.2, 0.0);
    }
    assert!(with.observe().object_twist.is_some());
    assert_eq!(without.observe().object_twist, None);
    assert!(without.truth().object_twist.is_some());
    let (a, b) = (with.observe(), without.observe());
    assert_eq!((a.robot, a.object, a.v), (b.robot, b.object, b.v));
}

#[test]
fn a_delay_applies_each_command_periods_later() {
    let commands: Vec<(f64, f64)> = (0..12)
        .map(|k| (0.02 * k as f64, 0.05 * (k as f64 * 0.7).sin()))
        .collect();
    for delay in [1u32, 2] {
        let settings = SensingSettings {
            delay_periods: delay,
            ..Default::default()
        };
        let mut delayed = sensed([0.0; 9], &settings);
        let mut direct = model_plant([0.0; 9]);
        // Until the first command arrives the robot holds its velocity
        // (zero from rest).
        let lag = delay as usize;
        let shifted = std::iter::repeat_n((0.0, 0.0), lag).chain(commands.iter().copied());
        for (k, ((v, w), (dv, dw))) in commands.iter().zip(shifted).enumerate() {
            delayed.step(*v, *w);
            direct.step(dv, dw);
            assert_eq!(
                delayed.observe(),
                direct.observe(),
                "delay {delay}, step {k}"
            );
        }
    }
    // From a moving start, the robot keeps its start velocity meanwhile.
    let start = [0.0, 0.0, 0.0, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0];
    let settings = SensingSettings {
        delay_periods: 1,
        ..Default::default()
    };
    let mut p = sensed(start, &settings);
    p.step(0.0, 0.0);
    let o = p.observe();
    assert!(
        (o.v - 0.2).abs() < 1e-12 && (o.omega - 0.1).abs() < 1e-12,
        "{o:?}"
    );
    p.step(0.0, 0.0);
    assert!(p.observe().v.abs() < 1e-12);
}

#[test]
fn object_pose_is_the_truth_for_scoring() {
    let settings = SensingSettings {
        position_sigma_m: 0.01,
        angle_sigma_deg: 1.0,
        ..Default::default()
    };
    let mut p = sensed([0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0], &settings);
    for _ in 0..5 {
        p.step(0.2, 0.0);
        assert_eq!(p.object_pose(), p.inner().object_pose());
        assert_eq!(p.object_pose(), p.truth().object);
        assert_ne!(p.object_pose(), p.observe().object);
        assert_eq!(p.time(), p.inner().time());
        assert_eq!(p.dt(), 0.1);
    }
}

#[test]
fn the_realistic_preset_wraps_the_physics_plant() {
    let r = SensingSettings::realistic();
    assert_eq!(r.position_sigma_m, 0.002);
    assert_eq!(r.angle_sigma_deg, 0.5);
    assert!(!r.twist);
    assert_eq!(r.delay_periods, 1);
    r.validate().unwrap();
    let physics = PhysicsPlant::new(
        &RobotParams::default(),
        &ObjectParams::default(),
        &PhysicsSettings::default(),
        &[0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
        0.1,
    )
    .unwrap();
    let inner: Box<dyn Plant> = Box::new(physics);
    let mut p = Sensed::new(inner, &r).unwrap();
    for _ in 0..10 {
        p.step(0.2, 0.0);
    }
    let (o, truth) = (p.observe(), p.object_pose());
    assert_eq!(o.object_twist, None);
    let gap = (o.object[0] - truth[0]).hypot(o.object[1] - truth[1]);
    assert!(gap > 0.0 && gap < 0.02, "noise {gap} m");
    assert!(
        (truth[0] - (0.463 + 0.2)).abs() < 0.01,
        "pushed 1 s at 0.2: {truth:?}"
    );
}

#[test]
fn settings_validate_name_their_fields_and_round_trip_through_json() {
    let d = SensingSettings::default();
    d.validate().unwrap();
    assert_eq!(
        (
            d.position_sigma_m,
            d.angle_sigma_deg,
            d.twist,
            d.delay_periods
        ),
        (0.0, 0.0, true, 0)
    );
    let cases = [
        (
            SensingSettings {
                position_sigma_m: -1e-3,
                ..d
            },
            "plant.sensing.position_sigma_m",
        ),
        (
            SensingSettings {
                position_sigma_m: f64::INFINITY,
                ..d
            },
            "plant.sensing.position_sigma_m",
        ),
        (
            SensingSettings {
                angle_sigma_deg: 90.0,
                ..d
            },
            "plant.sensing.angle_sigma_deg",
        ),
        (
            SensingSettings {
                delay_periods: 6,
                ..d
            },
            "plant.sensing.delay_periods",
        ),
    ];
    for (s, field) in cases {
        assert_eq!(s.validate().unwrap_err().field, field);
        let e = Sensed::new(model_plant([0.0; 9]), &s).unwrap_err();
        assert_eq!(e.field, field);
    }
    let r = SensingSettings {
        seed: 99,
        ..SensingSettings::realistic()
    };
    let json = serde_json::to_string(&r).unwrap();
    assert_eq!(serde_json::from_str::<SensingSettings>(&json).unwrap(), r);
    assert_eq!(serde_json::from_str::<SensingSettings>("{}").unwrap(), d);
    let e = serde_json::from_str::<SensingSettings>(r#"{"twsit": false}"#).unwrap_err();
    assert!(e.to_string().contains("twsit"), "{e}");
}
