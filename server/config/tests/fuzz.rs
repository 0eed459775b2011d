//! Property tests of the API boundary: arbitrary proto messages (NaN,
//! infinities, huge, tiny and negative values, wrong lengths, missing
//! messages, unknown enum numbers, long names) never make the checked
//! conversion panic, and whatever it accepts is what the rest of the
//! server relies on: a configuration that validates and travels to the
//! workers unchanged, and states, goals, controls and observations within
//! their documented bounds.

use freepush_config::convert::{
    self, config_from_proto, config_to_proto, PlanInput, ProtoDefaults, SessionSetup,
    SimulateInput, MAX_MAGNITUDE, MAX_NAME_CHARS, MAX_SIMULATE_CONTROL, MAX_SIMULATE_CONTROLS,
    MAX_SIMULATE_DT, MAX_SIMULATE_SECONDS, MAX_SIMULATE_SPEED, MIN_SIMULATE_INERTIA_FRACTION,
};
use freepush_config::mpc::MAX_DEADLINE_MS;
use freepush_config::Config;
use freepush_proto::v1 as pb;
use proptest::prelude::*;

fn config(cases: u32) -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|c| c.parse().ok())
        .unwrap_or(cases);
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Any double, weighted towards the hostile ones and the edges of the
/// settings' ranges.
fn double() -> BoxedStrategy<f64> {
    prop_oneof![
        3 => any::<f64>(),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(f64::MAX),
        1 => Just(-f64::MAX),
        1 => Just(f64::MIN_POSITIVE),
        1 => Just(f64::from_bits(1)),
        1 => Just(1e300),
        1 => Just(-1e300),
        1 => Just(-0.0),
        1 => Just(0.0),
        1 => prop::sample::select(vec![
            0.001, 0.01, 0.02, 0.05, 0.1, 0.27, 0.5, 0.585, 1.0, 1.5, 5.0, 10.0, 20.0, 50.0,
            89.0, 1000.0, 1e4, 1e5, 1e6, 1e-6, 1e-15, MAX_DEADLINE_MS, 1e6 + 1.0, 1e30,
        ]),
        4 => -2.0..2.0f64,
        4 => 0.0..100.0f64,
    ]
    .boxed()
}

/// Usually an ordinary value, sometimes any [`double`] (so that requests
/// with many numbers are accepted now and then).
fn mostly_sane() -> BoxedStrategy<f64> {
    prop_oneof![12 => -2.0..2.0f64, 1 => double()].boxed()
}

/// An optional double: usually unset (the default), else [`double`].
fn field() -> BoxedStrategy<Option<f64>> {
    proptest::option::weighted(0.3, double()).boxed()
}

fn count() -> BoxedStrategy<Option<u32>> {
    proptest::option::weighted(
        0.3,
        prop_oneof![
            any::<u32>(),
            Just(u32::MAX),
            Just(0u32),
            0u32..300,
            9_990u32..10_010
        ],
    )
    .boxed()
}

fn enum_number() -> BoxedStrategy<i32> {
    prop_oneof![4 => 0i32..3, 1 => any::<i32>(), 1 => Just(-1i32)].boxed()
}

/// A repeated double of any length, usually empty or the right one.
fn weights(right: usize) -> BoxedStrategy<Vec<f64>> {
    prop_oneof![
        3 => Just(vec![]),
        3 => proptest::collection::vec(double(), right),
        1 => proptest::collection::vec(double(), 0..8),
    ]
    .boxed()
}

fn robot() -> impl Strategy<Value = pb::RobotParams> {
    (field(), field(), field(), field(), field()).prop_map(
        |(radius, v_max, omega_max, a_max, xi_max)| pb::RobotParams {
            radius,
            v_max,
            omega_max,
            a_max,
            xi_max,
        },
    )
}

fn object() -> impl Strategy<Value = pb::ObjectParams> {
    (
        field(),
        field(),
        field(),
        field(),
        field(),
        field(),
        enum_number(),
        field(),
        field(),
    )
        .prop_map(
            |(
                depth,
                width,
                mass,
                inertia,
                mu,
                friction_steepness,
                friction_model,
                contact_mu,
                contact_steepness,
            )| {
                pb::ObjectParams {
                    depth,
                    width,
                    mass,
                    inertia,
                    mu,
                    friction_steepness,
                    friction_model,
                    contact_mu,
                    contact_steepness,
                }
            },
        )
}

fn mpc() -> impl Strategy<Value = pb::MpcSettings> {
    (
        (
            count(),
            field(),
            count(),
            weights(3),
            weights(2),
            field(),
            field(),
            field(),
        ),
        (
            field(),
            field(),
            field(),
            field(),
            count(),
            enum_number(),
            field(),
        ),
        (
            field(),
            field(),
            field(),
            enum_number(),
            field(),
            proptest::option::of(any::<bool>()),
        ),
        (
            field(),
            field(),
            count(),
            proptest::option::of(any::<bool>()),
            field(),
        ),
        (
            count(),
            count(),
            field(),
            field(),
            field(),
            field(),
            enum_number(),
        ),
    )
        .prop_map(
            |(
                (
                    horizon,
                    dt,
                    substeps,
                    q,
                    r,
                    stage_position_weight,
                    path_weight,
                    path_lag_fraction,
                ),
                (phi_max_deg, d_margin, min_push_force, deadline_ms, max_iter, hessian, tol),
                (route_speed, route_radius, route_weight, mode, stable_contact_mu, routes),
                (
                    route_finish_length,
                    route_finish_factor,
                    delay_periods,
                    estimate_delay,
                    route_terminal_weight,
                ),
                (
                    warm_iterations,
                    cold_iterations,
                    truncate_violation,
                    contact_angle_weight,
                    route_cruise_speed,
                    route_approach_length,
                    linear_solver,
                ),
            )| pb::MpcSettings {
                horizon,
                dt,
                substeps,
                q,
                r,
                stage_position_weight,
                contact_angle_weight,
                phi_max_deg,
                d_margin,
                min_push_force,
                deadline_ms,
                max_iter,
                warm_iterations,
                cold_iterations,
                truncate_violation,
                hessian,
                linear_solver,
                tol,
                path_weight,
                path_lag_fraction,
                routes,
                route_speed,
                route_radius,
                route_weight,
                route_finish_length,
                route_finish_factor,
                route_cruise_speed,
                route_approach_length,
                route_terminal_weight,
                mode,
                stable_contact_mu,
                delay_periods,
                estimate_delay,
            },
        )
}

fn adaptation() -> impl Strategy<Value = pb::AdaptationSettings> {
    (
        proptest::option::of(any::<bool>()),
        count(),
        count(),
        count(),
        (field(), field(), field(), field(), field()),
    )
        .prop_map(
            |(
                enabled,
                window,
                min_samples,
                segment,
                (min_speed, min_scale, max_scale, noise_m, prior_fraction),
            )| {
                pb::AdaptationSettings {
                    enabled,
                    window,
                    min_samples,
                    segment,
                    min_speed,
                    min_scale,
                    max_scale,
                    noise_m,
                    prior_fraction,
                }
            },
        )
}

/// A path message: a few waypoints, any of them odd, any speed and finish.
fn path() -> impl Strategy<Value = pb::Path> {
    (
        proptest::collection::vec((double(), double(), field()), 0..6),
        field(),
        enum_number(),
        any::<bool>(),
    )
        .prop_map(|(points, speed, finish, repeat)| {
            let mut points: Vec<pb::Waypoint> = points
                .into_iter()
                .map(|(x, y, theta)| pb::Waypoint { x, y, theta })
                .collect();
            if repeat && !points.is_empty() {
                points.push(points[points.len() - 1]);
            }
            pb::Path {
                points,
                speed,
                finish,
            }
        })
}

/// A configuration message with any of its parts missing.
fn proto_config() -> impl Strategy<Value = pb::Config> {
    (
        proptest::option::of(robot()),
        proptest::option::of(object()),
        proptest::option::of(mpc()),
        proptest::option::of(adaptation()),
    )
        .prop_map(|(robot, object, mpc, adaptation)| pb::Config {
            robot,
            object,
            mpc,
            adaptation,
        })
}

fn goal() -> impl Strategy<Value = pb::Goal> {
    (double(), double(), double()).prop_map(|(x, y, theta)| pb::Goal { x, y, theta })
}

fn pose() -> impl Strategy<Value = pb::Pose2D> {
    (double(), double(), double()).prop_map(|(x, y, theta)| pb::Pose2D { x, y, theta })
}

fn state() -> impl Strategy<Value = Option<pb::State>> {
    proptest::option::weighted(
        0.9,
        prop_oneof![
            4 => proptest::collection::vec(mostly_sane(), 9),
            1 => proptest::collection::vec(double(), 9),
            1 => proptest::collection::vec(mostly_sane(), 0..20),
        ]
        .prop_map(|values| pb::State { values }),
    )
}

fn observation() -> impl Strategy<Value = pb::Observation> {
    (
        double(),
        any::<u64>(),
        proptest::option::weighted(0.9, pose()),
        double(),
        double(),
        proptest::option::weighted(0.9, pose()),
        proptest::option::of(
            (double(), double(), double()).prop_map(|(vx, vy, omega)| pb::Twist2D {
                vx,
                vy,
                omega,
            }),
        ),
    )
        .prop_map(
            |(client_time, seq, robot, v, omega, object, object_twist)| pb::Observation {
                client_time,
                seq,
                robot,
                v,
                omega,
                object,
                object_twist,
            },
        )
}

fn bounded(x: &[f64]) -> bool {
    x.iter().all(|v| v.is_finite() && v.abs() <= MAX_MAGNITUDE)
}

/// What every accepted configuration must satisfy.
fn check_accepted(c: &Config, defaults: &ProtoDefaults) -> Result<(), TestCaseError> {
    prop_assert!(c.validate().is_ok(), "accepted but invalid: {c:?}");
    // The workers get exactly this configuration back.
    let again = config_from_proto(Some(&config_to_proto(c)), defaults);
    prop_assert_eq!(again.as_ref(), Ok(c));
    // Every setting is finite and bounded (no overflow downstream).
    prop_assert!(c.mpc.deadline_ms <= MAX_DEADLINE_MS);
    prop_assert!((2..=200).contains(&c.mpc.horizon) && (1..=20).contains(&c.mpc.substeps));
    let _ = c.model();
    Ok(())
}

proptest! {
    #![proptest_config(config(8192))]

    #[test]
    fn any_config_is_refused_or_valid(
        c in proptest::option::of(proto_config()),
        default_deadline in prop_oneof![Just(50.0), 1.0..=MAX_DEADLINE_MS],
    ) {
        let defaults = ProtoDefaults { deadline_ms: default_deadline };
        match config_from_proto(c.as_ref(), &defaults) {
            Ok(accepted) => check_accepted(&accepted, &defaults)?,
            Err(e) => {
                prop_assert!(!e.field.is_empty(), "{e}");
                prop_assert!(!e.reason.is_empty(), "{e}");
            }
        }
    }

    #[test]
    fn any_session_config_is_refused_or_usable(
        config in proptest::option::of(proto_config()),
        goal in proptest::option::weighted(0.9, goal()),
        path in proptest::option::weighted(0.2, path()),
        include_plan in any::<bool>(),
        goal_tolerance in field(),
        contact_tolerance in field(),
        on_miss in -1i32..4,
        max_reroute_travel in field(),
        name in prop_oneof![Just(String::new()), ".{0,20}", ".{190,260}"],
    ) {
        let s = pb::SessionConfig {
            config,
            goal,
            include_plan,
            goal_tolerance,
            contact_tolerance,
            session_name: name.clone(),
            path,
            on_miss,
            max_reroute_travel,
        };
        let defaults = ProtoDefaults::default();
        if let Ok(setup) = SessionSetup::from_proto(&s, &defaults) {
            check_accepted(&setup.config, &defaults)?;
            prop_assert!(setup.settings.validate().is_ok());
            prop_assert!(bounded(&setup.goal.0));
            if let Some(p) = &setup.path {
                prop_assert!(p.points().len() >= 2);
                prop_assert!(p.length().is_finite() && p.length() > 0.0);
                prop_assert!(p.speed() > 0.0 && p.speed() <= setup.config.robot.v_max);
                prop_assert_eq!(setup.goal.0, p.end_goal());
            }
            prop_assert!(setup.name.chars().count() <= MAX_NAME_CHARS);
            prop_assert!(name.starts_with(&setup.name));
        }
    }

    #[test]
    fn any_plan_request_is_refused_or_bounded(
        config in proptest::option::of(proto_config()),
        state in state(),
        goal in proptest::option::weighted(0.9, goal()),
    ) {
        let r = pb::PlanRequest { config, state, goal };
        let defaults = ProtoDefaults::default();
        if let Ok(input) = PlanInput::from_proto(&r, &defaults) {
            check_accepted(&input.config, &defaults)?;
            prop_assert!(bounded(&input.state) && bounded(&input.goal.0));
        }
    }

    #[test]
    fn any_observation_and_goal_are_refused_or_bounded(o in observation(), g in goal()) {
        if let Ok(c) = convert::observation(&o) {
            let obs = c.observation;
            prop_assert!(obs.time.is_finite());
            prop_assert!(bounded(&obs.robot) && bounded(&obs.object));
            prop_assert!(bounded(&[obs.v, obs.omega]));
            prop_assert!(obs.object_twist.is_none_or(|t| bounded(&t)));
            prop_assert_eq!(c.seq, o.seq);
        } else {
            let e = convert::observation(&o).unwrap_err();
            prop_assert!(e.field.starts_with("observation"), "{e}");
        }
        match convert::goal(&g) {
            Ok(g) => prop_assert!(bounded(&g.0)),
            Err(e) => prop_assert!(e.field.starts_with("goal."), "{e}"),
        }
    }
}

/// Controls: usually a few, sometimes just over the count limit.
fn controls() -> impl Strategy<Value = Vec<pb::ControlInput>> {
    let control = (mostly_sane(), mostly_sane()).prop_map(|(a, xi)| pb::ControlInput { a, xi });
    prop_oneof![
        20 => proptest::collection::vec(control, 0..12),
        1 => Just(vec![pb::ControlInput::default(); MAX_SIMULATE_CONTROLS + 1]),
        1 => Just(vec![pb::ControlInput::default(); MAX_SIMULATE_CONTROLS]),
    ]
}

proptest! {
    #![proptest_config(config(4096))]

    #[test]
    fn any_simulate_request_is_refused_or_within_the_simulate_bounds(
        config in proptest::option::of(proto_config()),
        x0 in state(),
        controls in controls(),
        dt in prop_oneof![1 => double(), 3 => 0.0..=1.0f64],
    ) {
        let r = pb::SimulateRequest { config, x0, controls, dt };
        let defaults = ProtoDefaults::default();
        if let Ok(input) = SimulateInput::from_proto(&r, &defaults) {
            check_accepted(&input.config, &defaults)?;
            prop_assert!(bounded(&input.x0));
            for i in [3, 4, 7, 8] {
                prop_assert!(input.x0[i].abs() <= MAX_SIMULATE_SPEED);
            }
            prop_assert!(input.controls.len() <= MAX_SIMULATE_CONTROLS);
            prop_assert!(input
                .controls
                .iter()
                .flatten()
                .all(|u| u.is_finite() && u.abs() <= MAX_SIMULATE_CONTROL));
            prop_assert!(input.dt > 0.0 && input.dt <= MAX_SIMULATE_DT);
            prop_assert!(input.dt * input.controls.len() as f64 <= MAX_SIMULATE_SECONDS);
            let o = &input.config.object;
            let uniform = o.mass * (o.depth * o.depth + o.width * o.width) / 12.0;
            prop_assert!(o.inertia() >= MIN_SIMULATE_INERTIA_FRACTION * uniform * (1.0 - 1e-12));
        }
    }
}
