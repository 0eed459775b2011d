//! The physics plant against physics worked out by hand: rest, Coulomb
//! sliding, pushing, robot kinematics, contact friction, torque sign, and
//! its settings.

use freepush_model::params::GRAVITY;
use freepush_model::{FrictionModel, Model, ObjectParams, Observation, RobotParams, State};
use freepush_plant::model::ModelPlant;
use freepush_plant::physics::{FloorFriction, PhysicsPlant, PhysicsSettings};
use freepush_plant::Plant;

fn plant(
    robot: &RobotParams,
    object: &ObjectParams,
    settings: &PhysicsSettings,
    start: &State,
    dt: f64,
) -> PhysicsPlant {
    PhysicsPlant::new(robot, object, settings, start, dt).expect("valid scene")
}

fn default_plant(start: &State) -> PhysicsPlant {
    plant(
        &RobotParams::default(),
        &ObjectParams::default(),
        &PhysicsSettings::default(),
        start,
        0.1,
    )
}

/// A start at `(φ, d)` with the robot and the box moving at `v` together.
fn moving(v: f64, phi: f64, d: f64) -> State {
    [0.0, 0.0, 0.0, v, 0.0, phi, d, 0.0, 0.0]
}

fn speed(o: &Observation) -> f64 {
    let t = o
        .object_twist
        .expect("the physics plant measures the twist");
    t[0].hypot(t[1])
}

#[test]
fn box_at_rest_with_the_robot_touching_stays_at_rest() {
    let (robot, object) = (RobotParams::default(), ObjectParams::default());
    for lock_tilt in [true, false] {
        for floor_friction in [
            FloorFriction::Exact,
            FloorFriction::RapierCoulomb,
            FloorFriction::RapierTwist,
        ] {
            let settings = PhysicsSettings {
                lock_tilt,
                floor_friction,
                ..Default::default()
            };
            let mut p = plant(&robot, &object, &settings, &[0.0; 9], 0.1);
            let o0 = p.observe();
            for _ in 0..20 {
                p.step(0.0, 0.0);
            }
            let o = p.observe();
            let drift = (o.object[0] - o0.object[0]).hypot(o.object[1] - o0.object[1]);
            let label = format!("lock_tilt {lock_tilt}, {floor_friction:?}");
            assert!(drift < 1e-3, "{label}: drifted {drift} m in 2 s");
            assert!((o.object[2] - o0.object[2]).abs() < 1e-3, "{label}: turned");
            assert!(speed(&o) < 1e-3, "{label}: still moving at {}", speed(&o));
            assert_eq!(o.robot, o0.robot, "{label}: the robot moved");
            // It rests on the floor under its weight.
            let z = p.box_elevation();
            assert!((z - 0.2).abs() < 1e-3, "{label}: box centre at z = {z}");
            let n = p.floor_normal_force();
            let mg = object.mass * GRAVITY;
            // (A free tilt lets the load of one physics step wobble.)
            let tolerance = if lock_tilt { 0.01 } else { 0.05 };
            assert!(
                (n - mg).abs() < tolerance * mg,
                "{label}: floor carries {n} N"
            );
            assert!((o.time - 2.0).abs() < 1e-9);
        }
    }
}

/// A box launched forward at 0.5 m/s (the robot brakes at 20 m/s² and
/// falls behind at once) slides to a stop under `μ m g`.
fn launched(mu: f64, contact_mu: f64, floor_friction: FloorFriction) -> (f64, f64, f64) {
    let robot = RobotParams {
        a_max: 20.0,
        ..Default::default()
    };
    let object = ObjectParams {
        mu,
        ..Default::default()
    };
    let settings = PhysicsSettings {
        contact_mu,
        floor_friction,
        ..Default::default()
    };
    let v0 = 0.5;
    let mut p = plant(&robot, &object, &settings, &moving(v0, 0.0, 0.0), 0.01);
    let x0 = p.observe().object[0];
    let mut samples = Vec::new();
    let mut stop_time = None;
    for _ in 0..100 {
        p.step(0.0, 0.0);
        let o = p.observe();
        samples.push((o.time, speed(&o)));
        if stop_time.is_none() && speed(&o) < 1e-3 {
            stop_time = Some(o.time);
        }
    }
    let o = p.observe();
    assert!(p.contact_friction().robot_box.is_none(), "the robot let go");
    assert!(speed(&o) < 1e-4, "the box still moves at {}", speed(&o));
    // Deceleration from two samples while sliding free of the robot.
    let (t1, s1) = samples[2];
    let &(t2, s2) = samples
        .iter()
        .rev()
        .find(|s| s.1 > 0.05)
        .expect("slides a while");
    let decel = (s1 - s2) / (t2 - t1);
    let distance = o.object[0] - x0;
    let stop = stop_time.expect("stops");
    let mu_g = mu * GRAVITY;
    println!(
        "{floor_friction:?} μ {mu}: deceleration {decel:.4} m/s² = {:.4} μg, distance {distance:.5} m \
         (Coulomb {:.5}), stopped at {stop:.2} s (Coulomb {:.3})",
        decel / mu_g,
        v0 * v0 / (2.0 * mu_g),
        v0 / mu_g
    );
    (
        decel / mu_g,
        distance / (v0 * v0 / (2.0 * mu_g)),
        stop / (v0 / mu_g),
    )
}

#[test]
fn floor_friction_is_coulomb_a_launched_box_stops_at_mu_g() {
    // A high robot-box friction must not leak into the floor contact.
    for (mu, contact_mu) in [(0.4, 0.1), (0.2, 1.0)] {
        let (decel, distance, stop) = launched(mu, contact_mu, FloorFriction::Exact);
        assert!((decel - 1.0).abs() < 0.03, "deceleration {decel} μg");
        assert!(
            (distance - 1.0).abs() < 0.05,
            "distance {distance} of Coulomb's"
        );
        // It stops (the model's sigmoid at k = 1 would leave it coasting:
        // at 0.5 m/s it gives a quarter of μ m g) within a sample of the
        // Coulomb stopping time.
        assert!(stop < 1.1, "stopped at {stop} of Coulomb's time");
    }
}

#[test]
fn rapier_friction_solvers_behave_as_documented() {
    // FloorFriction's documentation: rapier's per-point Coulomb friction
    // settles at 0.81 μ m g on a box sliding straight; its twist model is
    // exact there.
    let (coulomb, _, _) = launched(0.4, 0.1, FloorFriction::RapierCoulomb);
    assert!((coulomb - 0.81).abs() < 0.04, "rapier Coulomb {coulomb} μg");
    let (twist, _, _) = launched(0.4, 0.1, FloorFriction::RapierTwist);
    assert!((twist - 1.0).abs() < 0.03, "rapier twist {twist} μg");
}

/// A planar box on four equal corner loads with isotropic Coulomb
/// friction, regularised over 10 µm/s and integrated in 2 µs steps: the
/// displacement and yaw change after `t_end` from velocity `v`.
fn coulomb_reference(v: [f64; 3], object: &ObjectParams, yaw0: f64, t_end: f64) -> [f64; 3] {
    let (a, b) = (object.depth / 2.0, object.width / 2.0);
    let (m, inertia) = (object.mass, object.inertia());
    let load = object.mu * m * GRAVITY / 4.0;
    let (eps, h) = (1e-5, 2e-6);
    let (mut p, mut v) = ([0.0, 0.0, yaw0], v);
    for _ in 0..(t_end / h).round() as usize {
        let (s, c) = p[2].sin_cos();
        let mut f = [0.0; 3];
        for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            let r = [c * sx * a - s * sy * b, s * sx * a + c * sy * b];
            let u = [v[0] - v[2] * r[1], v[1] + v[2] * r[0]];
            let n = (u[0] * u[0] + u[1] * u[1] + eps * eps).sqrt();
            let g = [-load * u[0] / n, -load * u[1] / n];
            f[0] += g[0];
            f[1] += g[1];
            f[2] += r[0] * g[1] - r[1] * g[0];
        }
        v = [
            v[0] + h * f[0] / m,
            v[1] + h * f[1] / m,
            v[2] + h * f[2] / inertia,
        ];
        p = [p[0] + h * v[0], p[1] + h * v[1], p[2] + h * v[2]];
    }
    [p[0], p[1], p[2] - yaw0]
}

#[test]
fn a_box_sliding_and_spinning_follows_exact_coulomb_friction() {
    let robot = RobotParams {
        a_max: 20.0,
        ..Default::default()
    };
    let object = ObjectParams::default();
    let model = Model::new(robot, object);
    // The box leaves the robot at 0.5 m/s straight ahead, spinning at
    // 2 rad/s (ḋ cancels the sideways speed the spin about the robot would
    // give).
    let spin = 2.0;
    let start = [0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, spin, spin * model.s];
    let mut results = Vec::new();
    for floor_friction in [FloorFriction::Exact, FloorFriction::RapierTwist] {
        let settings = PhysicsSettings {
            floor_friction,
            ..Default::default()
        };
        let mut p = plant(&robot, &object, &settings, &start, 0.01);
        let o0 = p.observe();
        let v = o0.object_twist.unwrap();
        assert!((v[0] - 0.5).abs() < 1e-6 && v[1].abs() < 1e-6 && (v[2] - spin).abs() < 1e-6);
        for _ in 0..50 {
            p.step(0.0, 0.0);
        }
        let o = p.observe();
        assert!(speed(&o) < 1e-4 && o.object_twist.unwrap()[2].abs() < 1e-3);
        let got = [
            o.object[0] - o0.object[0],
            o.object[1] - o0.object[1],
            o.object[2] - o0.object[2],
        ];
        results.push(got);
    }
    let want = coulomb_reference(model.object_velocity(&start), &object, 0.0, 0.5);
    println!(
        "reference {want:?}, exact {:?}, rapier twist {:?}",
        results[0], results[1]
    );
    let exact = results[0];
    let travel = want[0].hypot(want[1]);
    assert!(
        (exact[0] - want[0]).hypot(exact[1] - want[1]) < 0.05 * travel,
        "exact friction slid {exact:?}, Coulomb {want:?}"
    );
    assert!(
        (exact[2] - want[2]).abs() < 0.05 * want[2].abs(),
        "exact friction turned {}, Coulomb {}",
        exact[2],
        want[2]
    );
    // FloorFriction's documentation: the twist model stops the spin of a
    // sliding box far too soon.
    assert!(
        results[1][2] < 0.7 * want[2],
        "rapier twist turned {}, Coulomb {}",
        results[1][2],
        want[2]
    );
}

#[test]
fn a_straight_push_moves_the_box_straight_ahead_in_contact() {
    let (robot, object) = (RobotParams::default(), ObjectParams::default());
    let model = Model::new(robot, object);
    for lock_tilt in [true, false] {
        let settings = PhysicsSettings {
            lock_tilt,
            ..Default::default()
        };
        let mut p = plant(&robot, &object, &settings, &moving(0.2, 0.0, 0.0), 0.1);
        let o0 = p.observe();
        for k in 0..30 {
            p.step(0.2, 0.0);
            let o = p.observe();
            let (phi, d, separation) = model.contact_coordinates(o.robot, o.object);
            // Robot centre depth/2 + radius behind the box centre, on its axis.
            assert!(
                separation.abs() < 2e-3 && d.abs() < 0.01,
                "lock_tilt {lock_tilt}, step {k}: separation {separation}, d {d}, φ {phi}"
            );
            assert!(p.box_tilt() < 1f64.to_radians(), "tilted {}", p.box_tilt());
        }
        let o = p.observe();
        let dx = o.object[0] - o0.object[0];
        assert!((dx - 0.6).abs() < 0.01, "moved {dx} m");
        assert!(
            (o.object[1] - o0.object[1]).abs() < 0.01,
            "strayed {}",
            o.object[1]
        );
        assert!(o.object[2].abs() < 0.05, "turned {}", o.object[2]);
        assert!((speed(&o) - 0.2).abs() < 0.01, "box speed {}", speed(&o));
        // Pushing takes about μ m g: the floor carries the weight.
        let n = p.floor_normal_force();
        let tolerance = if lock_tilt { 0.01 } else { 0.05 };
        assert!(
            (n - object.mass * GRAVITY).abs() < tolerance * n,
            "floor load {n}"
        );
    }
}

/// Unicycle pose after `t` at constant `(v, ω)` from the origin.
fn arc(v: f64, omega: f64, t: f64) -> [f64; 3] {
    let th = omega * t;
    [v / omega * th.sin(), v / omega * (1.0 - th.cos()), th]
}

#[test]
fn the_robot_tracks_commands_under_its_acceleration_limits() {
    let robot = RobotParams::default(); // a_max 0.5, ξ_max 1
    let object = ObjectParams::default();
    let settings = PhysicsSettings::default();
    // A step to 0.3 m/s takes 0.6 s at 0.5 m/s², and 0.5 rad/s takes 0.5 s.
    let mut p = plant(&robot, &object, &settings, &[0.0; 9], 0.1);
    for k in 1..=8 {
        p.step(0.3, 0.5);
        let o = p.observe();
        let t = 0.1 * k as f64;
        assert!(
            (o.v - (0.5 * t).min(0.3)).abs() < 1e-12,
            "v = {} at {t}",
            o.v
        );
        assert!(
            (o.omega - t.min(0.5)).abs() < 1e-12,
            "ω = {} at {t}",
            o.omega
        );
    }
    // Braking is limited too.
    p.step(0.0, 0.0);
    let o = p.observe();
    assert!((o.v - 0.25).abs() < 1e-12 && (o.omega - 0.4).abs() < 1e-12);

    // At constant (v, ω) the pose is the exact arc.
    let start = [0.0, 0.0, 0.0, 0.2, 0.4, 0.0, 0.0, 0.0, 0.0];
    let mut p = plant(&robot, &object, &settings, &start, 0.1);
    for _ in 0..20 {
        p.step(0.2, 0.4);
    }
    let want = arc(0.2, 0.4, 2.0);
    let got = p.observe().robot;
    for i in 0..3 {
        assert!(
            (got[i] - want[i]).abs() < 1e-9,
            "pose {got:?}, arc {want:?}"
        );
    }

    // Under changing commands within the limits, the pose agrees with the
    // model plant's (its robot integrates the same velocity loop by RK4;
    // the box cannot push a kinematic robot off its course).
    let model = Model::new(robot, object);
    // (The first command, 0.15 m/s, is the start speed.)
    let start = moving(0.15, 0.0, 0.0);
    let mut phys = plant(&robot, &object, &settings, &start, 0.1);
    let mut reference = ModelPlant::new(model, start, 0.1);
    for k in 0..60 {
        let kf = k as f64;
        let (v, w) = (0.15 + 0.1 * (0.3 * kf).sin(), 0.4 * (0.2 * kf).sin());
        phys.step(v, w);
        reference.step(v, w);
    }
    let (a, b) = (phys.observe(), reference.observe());
    for i in 0..3 {
        assert!(
            (a.robot[i] - b.robot[i]).abs() < 1e-6,
            "{:?} vs {:?}",
            a.robot,
            b.robot
        );
    }
    assert!((a.v - b.v).abs() < 1e-12 && (a.omega - b.omega).abs() < 1e-12);
}

#[test]
fn friction_coefficients_combine_as_configured() {
    let robot = RobotParams::default();
    for floor_friction in [
        FloorFriction::Exact,
        FloorFriction::RapierCoulomb,
        FloorFriction::RapierTwist,
    ] {
        for (mu, contact_mu) in [(0.4, 0.1), (0.2, 0.9), (0.6, 0.0), (0.0, 0.5)] {
            let object = ObjectParams {
                mu,
                ..Default::default()
            };
            let settings = PhysicsSettings {
                contact_mu,
                floor_friction,
                ..Default::default()
            };
            let mut p = plant(&robot, &object, &settings, &moving(0.1, 0.0, 0.0), 0.1);
            p.step(0.1, 0.0);
            let f = p.contact_friction();
            let floor = match floor_friction {
                FloorFriction::Exact => 0.0, // applied by the plant itself
                _ => mu,
            };
            let close = |x: Option<f64>, want: f64| x.is_some_and(|x| (x - want).abs() < 1e-6);
            assert!(close(f.robot_box, contact_mu), "{floor_friction:?}: {f:?}");
            assert!(close(f.box_floor, floor), "{floor_friction:?}: {f:?}");
        }
    }
}

#[test]
fn contact_friction_drags_the_box_along_the_robots_slip() {
    // The box turned 0.3 rad to the left of the robot: pushed straight,
    // the robot slides along the face towards the box's -y side (its
    // velocity has a component -v sin φ along the face tangent), and
    // friction drags the box that way: more friction, less sideways
    // drift to +y, until the contact sticks.
    let (robot, object) = (RobotParams::default(), ObjectParams::default());
    let lateral = |contact_mu: f64| {
        let settings = PhysicsSettings {
            contact_mu,
            ..Default::default()
        };
        let mut p = plant(&robot, &object, &settings, &moving(0.2, 0.3, 0.0), 0.1);
        for _ in 0..9 {
            p.step(0.2, 0.0);
        }
        p.observe().object[1]
    };
    let ys: Vec<f64> = [0.0, 0.1, 0.5, 1.0].into_iter().map(lateral).collect();
    println!("box y after 0.9 s for contact_mu 0, 0.1, 0.5, 1: {ys:?}");
    assert!(ys[1] < ys[0] - 0.005, "{ys:?}");
    assert!(ys[2] < ys[1] - 0.005, "{ys:?}");
    assert!(
        (ys[3] - ys[2]).abs() < 0.002,
        "sticking at 0.5 already: {ys:?}"
    );
}

#[test]
fn an_off_centre_push_turns_the_box_away_from_the_contact() {
    // The push force f along the face normal (+x of the box) acts at
    // (-depth/2, d) in the box frame: torque r × f = -d f, so contact at
    // d > 0 (left of the centre) turns the box clockwise, θ decreasing.
    // The model plant agrees in sign (same conventions).
    let (robot, object) = (RobotParams::default(), ObjectParams::default());
    let mut yaws = Vec::new();
    for d in [0.2, -0.2] {
        let mut p = default_plant(&moving(0.2, 0.0, d));
        let mut m = ModelPlant::new(Model::new(robot, object), moving(0.2, 0.0, d), 0.1);
        let mut previous = 0.0;
        for k in 0..10 {
            p.step(0.2, 0.0);
            m.step(0.2, 0.0);
            let yaw = p.observe().object[2];
            assert!(
                yaw * d < 0.0 && (yaw - previous) * d < 0.0,
                "d {d}, step {k}: yaw {yaw} after {previous}"
            );
            previous = yaw;
        }
        let model_yaw = m.observe().object[2];
        println!("d {d}: physics yaw {previous:.4}, model yaw {model_yaw:.4} after 1 s");
        assert!(previous.abs() > 0.05 && model_yaw * d < 0.0);
        yaws.push(previous);
    }
    assert!(
        (yaws[0] + yaws[1]).abs() < 0.05 * yaws[0].abs(),
        "mirror images: {yaws:?}"
    );
}

#[test]
fn with_a_frictionless_contact_it_agrees_with_the_model_made_coulomb() {
    // Two independent derivations of the same physics: the model's contact
    // dynamics with its friction made nearly Coulomb (isotropic, k = 1000
    // s/m), and the rigid-body simulation with a frictionless robot.
    let robot = RobotParams::default();
    let coulomb_like = ObjectParams {
        friction_model: FrictionModel::Isotropic,
        friction_steepness: 1000.0,
        ..Default::default()
    };
    let settings = PhysicsSettings {
        contact_mu: 0.0,
        ..Default::default()
    };
    for (d, omega) in [(0.2, 0.0), (0.0, 0.3), (0.1, -0.2)] {
        let start = moving(0.2, 0.0, d);
        let mut phys = plant(&robot, &ObjectParams::default(), &settings, &start, 0.1);
        let mut model = ModelPlant::new(Model::new(robot, coulomb_like), start, 0.1);
        let mut paper = ModelPlant::new(Model::new(robot, ObjectParams::default()), start, 0.1);
        for _ in 0..10 {
            phys.step(0.2, omega);
            model.step(0.2, omega);
            paper.step(0.2, omega);
        }
        let (a, b, c) = (
            phys.observe().object,
            model.observe().object,
            paper.observe().object,
        );
        println!("d {d}, ω {omega}: physics {a:?}, Coulomb-like model {b:?}, paper's model {c:?}");
        let gap = (a[0] - b[0]).hypot(a[1] - b[1]);
        assert!(gap < 0.01, "d {d}, ω {omega}: {gap} m apart");
        assert!(
            (a[2] - b[2]).abs() < 0.025,
            "d {d}, ω {omega}: yaw {} vs {}",
            a[2],
            b[2]
        );
        if d == 0.2 {
            // The paper's sigmoid (k = 1) is far weaker at 0.2 m/s: less
            // push force, so the off-centre push turns the box much less.
            assert!((a[2] - c[2]).abs() > 0.1, "yaw {} vs {}", a[2], c[2]);
        }
    }
}

#[test]
fn the_observed_twist_is_the_rate_of_the_observed_pose() {
    // Short periods, so that the twist is nearly linear over each.
    let dt = 0.01;
    let mut p = plant(
        &RobotParams::default(),
        &ObjectParams::default(),
        &PhysicsSettings::default(),
        &moving(0.2, 0.0, 0.05),
        dt,
    );
    let mut previous = p.observe();
    for _ in 0..150 {
        p.step(0.2, 0.3);
        let o = p.observe();
        let (a, b) = (previous.object_twist.unwrap(), o.object_twist.unwrap());
        for i in 0..3 {
            let rate = (o.object[i] - previous.object[i]) / dt;
            let mean = 0.5 * (a[i] + b[i]);
            assert!(
                (rate - mean).abs() < 0.01,
                "component {i}: rate {rate}, twist {mean}"
            );
        }
        assert!((o.time - previous.time - dt).abs() < 1e-12);
        previous = o;
    }
}

#[test]
fn settings_validate_name_their_fields_and_round_trip_through_json() {
    let d = PhysicsSettings::default();
    d.validate().unwrap();
    assert_eq!(d.contact_mu, 0.1);
    assert_eq!(d.box_height, 0.4);
    assert_eq!(d.timestep, 1.0 / 240.0);
    assert_eq!(d.solver_iterations, 4);
    assert!(d.lock_tilt);
    assert_eq!(d.floor_friction, FloorFriction::Exact);
    let cases = [
        (
            PhysicsSettings {
                contact_mu: -0.1,
                ..d
            },
            "plant.physics.contact_mu",
        ),
        (
            PhysicsSettings {
                contact_mu: f64::NAN,
                ..d
            },
            "plant.physics.contact_mu",
        ),
        (
            PhysicsSettings {
                box_height: 0.0,
                ..d
            },
            "plant.physics.box_height",
        ),
        (
            PhysicsSettings { timestep: 1.0, ..d },
            "plant.physics.timestep",
        ),
        (
            PhysicsSettings {
                solver_iterations: 0,
                ..d
            },
            "plant.physics.solver_iterations",
        ),
    ];
    for (s, field) in cases {
        assert_eq!(s.validate().unwrap_err().field, field);
        let e = PhysicsPlant::new(
            &RobotParams::default(),
            &ObjectParams::default(),
            &s,
            &[0.0; 9],
            0.1,
        )
        .unwrap_err();
        assert_eq!(e.field, field);
    }
    let new = |robot: RobotParams, start: State, dt: f64| {
        PhysicsPlant::new(&robot, &ObjectParams::default(), &d, &start, dt)
            .unwrap_err()
            .field
    };
    let bad_robot = RobotParams {
        radius: 0.0,
        ..Default::default()
    };
    assert_eq!(new(bad_robot, [0.0; 9], 0.1), "robot.radius");
    assert_eq!(new(RobotParams::default(), [0.0; 9], 0.0), "dt");
    let mut start = [0.0; 9];
    start[6] = f64::INFINITY;
    assert_eq!(new(RobotParams::default(), start, 0.1), "start");

    let s = PhysicsSettings {
        contact_mu: 0.3,
        box_height: 0.5,
        timestep: 0.002,
        solver_iterations: 8,
        lock_tilt: false,
        floor_friction: FloorFriction::RapierTwist,
    };
    let json = serde_json::to_string(&s).unwrap();
    assert!(json.contains("\"rapier_twist\""), "{json}");
    assert_eq!(serde_json::from_str::<PhysicsSettings>(&json).unwrap(), s);
    assert_eq!(serde_json::from_str::<PhysicsSettings>("{}").unwrap(), d);
    let partial: PhysicsSettings = serde_json::from_str(r#"{"contact_mu": 0.5}"#).unwrap();
    assert_eq!(
        partial,
        PhysicsSettings {
            contact_mu: 0.5,
            ..d
        }
    );
    let e = serde_json::from_str::<PhysicsSettings>(r#"{"contact_muu": 0.5}"#).unwrap_err();
    assert!(e.to_string().contains("contact_muu"), "{e}");
    assert!(serde_json::from_str::<PhysicsSettings>(r#"{"floor_friction": "magic"}"#).is_err());
}

#[test]
fn forty_seconds_at_ten_hertz() {
    // Cost of 400-step runs (printed, not asserted): a straight push in
    // contact all the way, and an open-loop weaving push that loses the box.
    for (label, weave) in [("straight push", 0.0), ("weaving push", 0.2)] {
        let mut p = default_plant(&moving(0.2, 0.0, 0.0));
        let t0 = std::time::Instant::now();
        for k in 0..400 {
            p.step(0.2, weave * (0.05 * k as f64).sin());
        }
        let elapsed = t0.elapsed();
        let o = p.observe();
        println!(
            "{label}: 400 steps of {} physics steps in {:.1} ms; box at {:?}",
            p.substeps(),
            elapsed.as_secs_f64() * 1e3,
            o.object
        );
        assert!(o.object.iter().all(|x| x.is_finite()));
    }
}
