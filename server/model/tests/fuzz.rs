//! Property tests of the model over everything the API accepts: any
//! robot and object parameters within their validated ranges
//! (`RobotParams::validate`, `ObjectParams::validate`), and states,
//! controls and observations within the bounds the request checks allow
//! (`freepush_config::convert`: magnitudes up to `MAX_MAGNITUDE` = 10⁶;
//! for Simulate, speeds up to 100 and controls up to 1000). Nothing may
//! panic, and finite input must give finite output.

use std::time::{Duration, Instant};

use freepush_model::{FrictionModel, Model, ObjectParams, Observation, RobotParams, State};
use proptest::prelude::*;

use freepush_config::convert::{
    MAX_MAGNITUDE, MAX_SIMULATE_CONTROL, MAX_SIMULATE_SPEED, MIN_SIMULATE_INERTIA_FRACTION,
};

/// Values in `[lo, hi]` weighted towards the edges: the bounds
/// themselves, uniform, and (for positive ranges) log-uniform.
fn within(lo: f64, hi: f64) -> BoxedStrategy<f64> {
    let mut options = vec![Just(lo).boxed(), Just(hi).boxed(), (lo..=hi).boxed()];
    if lo > 0.0 {
        let (a, b) = (lo.ln(), hi.ln());
        options.push((a..=b).prop_map(move |l| l.exp().clamp(lo, hi)).boxed());
    }
    proptest::strategy::Union::new(options).boxed()
}

/// Values in `[-m, m]`: zero, ±m, uniform, small, and log-uniform magnitudes.
fn magnitude(m: f64) -> BoxedStrategy<f64> {
    prop_oneof![
        Just(0.0),
        Just(m),
        Just(-m),
        -m..=m,
        -1.0..=1.0f64,
        (any::<bool>(), -30.0..=m.log10()).prop_map(|(neg, e)| {
            let v = 10f64.powf(e);
            if neg {
                -v
            } else {
                v
            }
        }),
    ]
    .boxed()
}

/// Robot parameters within `RobotParams::validate`'s ranges
/// (the limits are `(0, hi]`: tiny positive values are accepted).
fn robot() -> impl Strategy<Value = RobotParams> {
    (
        within(0.01, 5.0),
        within(1e-300, 5.0),
        within(1e-300, 10.0),
        within(1e-300, 20.0),
        within(1e-300, 50.0),
    )
        .prop_map(|(radius, v_max, omega_max, a_max, xi_max)| RobotParams {
            radius,
            v_max,
            omega_max,
            a_max,
            xi_max,
        })
}

/// Object parameters within `ObjectParams::validate`'s ranges.
fn object() -> impl Strategy<Value = ObjectParams> {
    (
        within(0.01, 10.0),
        within(0.01, 10.0),
        within(0.01, 1e4),
        proptest::option::of(within(1e-6, 1e5)),
        within(0.0, 5.0),
        within(0.01, 1000.0),
        any::<bool>(),
        within(0.0, 1.0),
        within(0.01, 200.0),
    )
        .prop_map(
            |(depth, width, mass, inertia, mu, k, iso, contact_mu, k_c)| ObjectParams {
                depth,
                width,
                mass,
                inertia,
                mu,
                friction_steepness: k,
                friction_model: if iso {
                    FrictionModel::Isotropic
                } else {
                    FrictionModel::Tanh
                },
                contact_mu,
                contact_steepness: k_c,
            },
        )
        .prop_map(|mut o| {
            // contact_mu as a fraction of what the box's yaw inertia allows
            // (`ObjectParams::validate`: m μ_c² depth² / 8 ≤ I).
            let most = (8.0 * o.inertia() / (o.mass * o.depth * o.depth)).sqrt();
            o.contact_mu *= most.min(1.0) * 0.999;
            o
        })
}

fn model() -> impl Strategy<Value = Model> {
    (robot(), object()).prop_map(|(r, o)| {
        r.validate()
            .expect("the strategy stays in the robot's ranges");
        o.validate()
            .expect("the strategy stays in the object's ranges");
        Model::new(r, o)
    })
}

/// Any state a Plan or an observation may give: every value up to 10⁶.
fn state() -> impl Strategy<Value = State> {
    proptest::array::uniform9(magnitude(MAX_MAGNITUDE))
}

/// A Simulate start state: positions up to 10⁶, speeds up to 100.
fn simulate_state() -> impl Strategy<Value = State> {
    state().prop_flat_map(|x| {
        (
            Just(x),
            proptest::array::uniform4(magnitude(MAX_SIMULATE_SPEED)),
        )
            .prop_map(|(mut x, speeds)| {
                for (i, v) in [3, 4, 7, 8].into_iter().zip(speeds) {
                    x[i] = v;
                }
                x
            })
    })
}

/// A model and a node of its OCP: the state within the OCP's bounds
/// (`0 ≤ v ≤ v_max`, `|ω| ≤ ω_max`, `|φ| ≤ 89°`, `|d| ≤ width/2`), contact
/// rates up to 10, the control within `a_max`, `ξ_max`.
fn ocp_point() -> impl Strategy<Value = (Model, State, [f64; 2])> {
    model().prop_flat_map(|m| {
        let r = m.robot;
        let (phi, d) = (89f64.to_radians(), m.object.width / 2.0);
        (
            Just(m),
            (
                proptest::array::uniform3(magnitude(MAX_MAGNITUDE)),
                within(0.0, r.v_max),
                within(-r.omega_max, r.omega_max),
                within(-phi, phi),
                within(-d, d),
                proptest::array::uniform2(magnitude(1.0)),
            )
                .prop_map(|(p, v, w, phi, d, rates)| {
                    [p[0], p[1], p[2], v, w, phi, d, rates[0], rates[1]]
                }),
            (within(-r.a_max, r.a_max), within(-r.xi_max, r.xi_max)).prop_map(|(a, xi)| [a, xi]),
        )
    })
}

fn control(m: f64) -> impl Strategy<Value = [f64; 2]> {
    proptest::array::uniform2(magnitude(m))
}

fn finite(x: &[f64]) -> bool {
    x.iter().all(|v| v.is_finite())
}

/// `cases` per property, or `PROPTEST_CASES` when set (for a longer hunt).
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

/// An observation: poses, speeds and twist up to 10⁶, any finite time.
fn observation() -> impl Strategy<Value = Observation> {
    (
        prop_oneof![magnitude(MAX_MAGNITUDE), magnitude(f64::MAX)],
        proptest::array::uniform3(magnitude(MAX_MAGNITUDE)),
        magnitude(MAX_MAGNITUDE),
        magnitude(MAX_MAGNITUDE),
        proptest::array::uniform3(magnitude(MAX_MAGNITUDE)),
        proptest::option::of(proptest::array::uniform3(magnitude(MAX_MAGNITUDE))),
    )
        .prop_map(
            |(time, robot, v, omega, object, object_twist)| Observation {
                time,
                robot,
                v,
                omega,
                object,
                object_twist,
            },
        )
}

proptest! {
    #![proptest_config(config(1024))]

    #[test]
    fn derivative_is_finite(m in model(), x in state(), u in control(MAX_MAGNITUDE)) {
        let f = m.derivative(&x, &u);
        prop_assert!(finite(&f), "f({x:?}, {u:?}) = {f:?} for {m:?}");
        let a = m.contact_accelerations(&x, &u);
        prop_assert!(finite(&a));
        prop_assert!(m.push_force(&x, &u).is_finite());
        prop_assert!(finite(&m.object_pose(&x)) && finite(&m.object_velocity(&x)));
    }
}

/// The model a fixed-step RK4 step of `h` seconds resolves, at a node
/// of its OCP with contact rates up to 1, when the robot's turn rate stays
/// within `omega` over the steps: a given inertia at least a tenth of the
/// uniform box's (as Simulate requires), the friction's slope `μ g k h ≤
/// 1` and the contact friction's `μ_c g k_c h ≤ 1`, a turn of at most half a radian per step (at `omega` plus a contact
/// rate of 1), a slide along the face of at most a quarter of the box per
/// step (at 1 m/s), and `κ h ≤ 5` with `κ = m s² / I`, which sets how
/// fast the relative yaw runs away when the box barely resists turning (at
/// 10, one case in about 200 000 overflowed: a 5 m robot, φ at 89°,
/// κ h = 9.97).
/// Outside this domain RK4 (the OCP's and the model plant's integrator) can
/// overflow to NaN for accepted settings: that is the explicit method's
/// step limit, not a bug (the OCP's solver then reports the invalid
/// number and the controller falls back; Simulate integrates adaptively).
fn resolved(m: &Model, h: f64, omega: f64) -> bool {
    let o = m.object;
    let uniform = o.mass * (o.depth * o.depth + o.width * o.width) / 12.0;
    let kappa = o.mass * m.s * m.s / o.inertia();
    o.inertia() >= MIN_SIMULATE_INERTIA_FRACTION * uniform
        && o.mu * 9.81 * o.friction_steepness * h <= 1.0
        && o.contact_mu * 9.81 * o.contact_steepness * h <= 1.0
        && kappa * h <= 5.0
        && (omega + 1.0) * h <= 0.5
        && h <= o.width.min(o.depth) / 4.0
}

proptest! {
    #![proptest_config(config(512))]

    #[test]
    fn rk4_and_track_velocity_never_panic(
        m in model(),
        x in state(),
        u in control(MAX_MAGNITUDE),
        dt in within(0.001, 1.0),
        substeps in 1usize..=20,
    ) {
        // Any accepted input: the result may overflow (see `resolved`), but
        // nothing panics.
        let _ = m.rk4(&x, &u, dt, substeps);
        let _ = m.track_velocity(&x, u[0], u[1], dt, substeps);
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        max_global_rejects: 1_000_000,
        ..config(1024)
    })]

    #[test]
    fn rk4_is_finite_when_its_step_resolves_the_model(
        (m, x, u) in ocp_point(),
        dt in within(0.001, 1.0),
        substeps in 1usize..=20,
    ) {
        // The control is held over the whole interval: the turn rate runs
        // up by ξ dt from the node's (once, 18 steps of 1/18 s at ξ = 50
        // rad/s² reached 50 rad/s and overflowed).
        let omega = m.robot.omega_max + u[1].abs() * dt;
        prop_assume!(resolved(&m, dt / substeps as f64, omega));
        let y = m.rk4(&x, &u, dt, substeps);
        prop_assert!(finite(&y), "rk4({x:?}, {u:?}, {dt}, {substeps}) = {y:?} for {m:?}");
    }

    #[test]
    fn track_velocity_is_finite_when_its_step_resolves_the_model(
        (m, x, _u) in ocp_point(),
        command in (0.0..=1.0f64, -1.0..=1.0f64),
        dt in within(0.001, 1.0),
        substeps in 1usize..=20,
    ) {
        let h = dt / substeps as f64;
        // The command is within the turn-rate limit, reached at most at the
        // acceleration limit.
        prop_assume!(resolved(&m, h, m.robot.omega_max + m.robot.xi_max * h));
        // A command within the robot's limits, reached with accelerations
        // within them: what a plant applies.
        let (v, omega) = (command.0 * m.robot.v_max, command.1 * m.robot.omega_max);
        prop_assume!((v - x[3]).abs() <= m.robot.a_max * dt && (omega - x[4]).abs() <= m.robot.xi_max * dt);
        let y = m.track_velocity(&x, v, omega, dt, substeps);
        prop_assert!(finite(&y), "track_velocity({x:?}, {v}, {omega}, {dt}, {substeps}) = {y:?} for {m:?}");
    }
}

proptest! {
    #![proptest_config(config(1024))]

    #[test]
    fn estimate_and_contact_check_are_finite(
        m in model(),
        first in observation(),
        mut second in observation(),
        gap in prop_oneof![
            Just(None),
            Just(Some(f64::from_bits(1))),
            Just(Some(1e-300)),
            magnitude(1.0).prop_map(|g| Some(g.abs())),
        ],
        tolerance in within(0.001, 1.0),
    ) {
        if let Some(g) = gap {
            // Close in time: rates by finite difference over a tiny step.
            second.time = first.time + g;
        }
        let a = m.estimate(&first, None);
        prop_assert!(finite(&a.state) && a.separation.is_finite(), "{first:?} -> {a:?}");
        let _ = m.contact_lost(&a, tolerance);
        let b = m.estimate(&second, Some((&first, &a)));
        let _ = m.contact_lost(&b, tolerance);
        // A finite difference over a subnormal time step (client clocks a
        // few ulps apart) overflows: the service refuses that observation
        // (`observation.client_time`, server/src/service/session.rs).
        let step = second.time - first.time;
        if second.object_twist.is_some() || step <= 0.0 || step >= 1e-300 {
            prop_assert!(
                finite(&b.state) && b.separation.is_finite(),
                "{second:?} after {first:?} -> {b:?} for {m:?}"
            );
        }
    }
}

/// Longest one `simulate` case may take (a few short controls).
const SIMULATE_CASE_LIMIT: Duration = Duration::from_secs(5);

/// A model Simulate accepts: a given inertia is at least a tenth of the
/// uniform box's.
fn simulate_model() -> impl Strategy<Value = Model> {
    (
        model(),
        proptest::option::of(within(MIN_SIMULATE_INERTIA_FRACTION, 1e3)),
    )
        .prop_filter_map("inertia out of range", |(m, factor)| {
            let mut o = m.object;
            o.inertia = None;
            o.inertia = factor.map(|f| (o.inertia() * f).clamp(1e-6, 1e5));
            (o.inertia()
                >= MIN_SIMULATE_INERTIA_FRACTION * o.mass * (o.depth * o.depth + o.width * o.width)
                    / 12.0
                    * 0.999999
                // The new inertia must also leave the contact unjammed.
                && o.validate().is_ok())
            .then(|| Model::new(m.robot, o))
        })
}

proptest! {
    #![proptest_config(config(128))]

    #[test]
    fn simulate_is_finite_and_bounded_in_time(
        m in simulate_model(),
        x in simulate_state(),
        controls in proptest::collection::vec(control(MAX_SIMULATE_CONTROL), 1..=3),
        dt in within(0.001, 0.1),
    ) {
        let started = Instant::now();
        let states = m.simulate(&x, &controls, dt);
        let took = started.elapsed();
        prop_assert_eq!(states.len(), controls.len());
        for s in &states {
            prop_assert!(finite(s), "simulate({x:?}, {controls:?}, {dt}) = {states:?} for {m:?}");
        }
        prop_assert!(took < SIMULATE_CASE_LIMIT, "simulate took {took:?}: {x:?} {controls:?} {dt} {m:?}");
    }
}
