//! Checks of the model against its independent forms and of every exact
//! derivative against central finite differences, on random states.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use crate::params::{FrictionModel, ObjectParams, RobotParams};
use crate::sens::{pose_function_derivatives, StepTape, NZ, POSE_INPUTS, REDUCED};
use crate::state::{Control, State, NU, NX};
use crate::{dae, Model, Observation};

fn random_state(rng: &mut SmallRng) -> (State, Control) {
    let x = [
        rng.random_range(-3.0..3.0),
        rng.random_range(-3.0..3.0),
        rng.random_range(-3.2..3.2),
        rng.random_range(-0.1..0.6),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.3..1.3),
        rng.random_range(-0.35..0.35),
        rng.random_range(-1.5..1.5),
        rng.random_range(-1.0..1.0),
    ];
    let u = [rng.random_range(-1.0..1.0), rng.random_range(-2.0..2.0)];
    (x, u)
}

fn models() -> Vec<Model> {
    let paper = Model::new(RobotParams::default(), ObjectParams::default());
    let other = Model::new(
        RobotParams {
            radius: 0.2,
            ..RobotParams::default()
        },
        ObjectParams {
            depth: 0.565,
            width: 0.755,
            mass: 8.0,
            inertia: Some(0.9),
            mu: 0.6,
            friction_steepness: 4.0,
            friction_model: FrictionModel::Tanh,
            contact_mu: 0.3,
            contact_steepness: 20.0,
        },
    );
    // A grippy bumper with a stiff smoothing: the contact friction's terms
    // at their largest.
    let bumper = Model::new(
        RobotParams::default(),
        ObjectParams {
            contact_mu: 0.8,
            contact_steepness: 60.0,
            ..ObjectParams::default()
        },
    );
    let iso = Model::new(
        RobotParams::default(),
        ObjectParams {
            friction_model: FrictionModel::Isotropic,
            friction_steepness: 20.0,
            ..ObjectParams::default()
        },
    );
    vec![paper, other, iso, bumper]
}

fn stacked(x: &State, u: &Control) -> [f64; NX + NU] {
    std::array::from_fn(|i| if i < NX { x[i] } else { u[i - NX] })
}

fn split(z: &[f64; NX + NU]) -> (State, Control) {
    (
        std::array::from_fn(|i| z[i]),
        std::array::from_fn(|i| z[NX + i]),
    )
}

/// Central difference of `g` at `z` along coordinate `j`.
fn central<const M: usize>(
    z: &[f64; NX + NU],
    j: usize,
    h: f64,
    g: impl Fn(&[f64; NX + NU]) -> [f64; M],
) -> [f64; M] {
    let mut zp = *z;
    let mut zm = *z;
    zp[j] += h;
    zm[j] -= h;
    let (gp, gm) = (g(&zp), g(&zm));
    std::array::from_fn(|i| (gp[i] - gm[i]) / (2.0 * h))
}

fn assert_close(what: &str, exact: f64, approx: f64, tol: f64) {
    let scale = 1.0 + exact.abs().max(approx.abs());
    assert!(
        (exact - approx).abs() <= tol * scale,
        "{what}: exact {exact:e} vs finite difference {approx:e}"
    );
}

#[test]
fn gcm_agrees_with_dae_on_random_states() {
    let mut rng = SmallRng::seed_from_u64(7);
    let mut worst: f64 = 0.0;
    for model in models() {
        for _ in 0..1000 {
            let (x, u) = random_state(&mut rng);
            let qdd = model.contact_accelerations(&x, &u);
            let fnorm = model.push_force(&x, &u);
            let d = dae::solve(&model, &x, &u).expect("DAE system is regular");
            for (a, b) in qdd.iter().zip(d.qdd) {
                worst = worst.max((a - b).abs());
                assert!(
                    (a - b).abs() < 1e-9,
                    "q̈ GCM {qdd:?} vs DAE {:?} at {x:?}",
                    d.qdd
                );
            }
            assert!(
                (fnorm - d.push_force).abs() < 1e-9,
                "f_n GCM {fnorm} vs DAE {} at {x:?}",
                d.push_force
            );
        }
    }
    assert!(
        worst > 0.0,
        "the comparison must see rounding, not identical code"
    );
}

#[test]
fn dynamics_jacobian_matches_finite_differences() {
    let mut rng = SmallRng::seed_from_u64(11);
    for model in models() {
        for _ in 0..50 {
            let (x, u) = random_state(&mut rng);
            let z = stacked(&x, &u);
            let dt = 0.1;
            let jac = model.step_jacobian(&x, &u, dt, 2);
            let value = model.rk4(&x, &u, dt, 2);
            for i in 0..NX {
                assert_close("F", jac.value[i], value[i], 1e-14);
            }
            for j in 0..NX + NU {
                let fd = central(&z, j, 1e-6, |z| {
                    let (x, u) = split(z);
                    model.rk4(&x, &u, dt, 2)
                });
                for i in 0..NX {
                    assert_close(&format!("dF{i}/dz{j}"), jac.jac[i][j], fd[i], 1e-6);
                }
            }
        }
    }
}

#[test]
fn step_hessian_matches_finite_differences_of_the_jacobian() {
    let mut rng = SmallRng::seed_from_u64(13);
    for model in models() {
        for _ in 0..20 {
            let (x, u) = random_state(&mut rng);
            let lambda: [f64; NX] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let z = stacked(&x, &u);
            let h = model.step_hessian(&x, &u, 0.1, 1, &lambda);
            for (b, &col) in REDUCED.iter().enumerate() {
                // d/dz_col of ∇(λᵀF) by central differences of the exact Jacobian.
                let fd = central(&z, col, 1e-5, |z| {
                    let (x, u) = split(z);
                    let j = model.step_jacobian(&x, &u, 0.1, 1).jac;
                    std::array::from_fn::<f64, { NX + NU }, _>(|c| {
                        (0..NX).map(|i| lambda[i] * j[i][c]).sum()
                    })
                });
                for (a, &row) in REDUCED.iter().enumerate() {
                    assert_close(&format!("H[{row}][{col}]"), h[a][b], fd[row], 1e-6);
                }
                // No curvature through x_r, y_r.
                assert!(fd[0].abs() < 1e-7 && fd[1].abs() < 1e-7);
            }
            for a in 0..NZ {
                for b in 0..NZ {
                    assert!((h[a][b] - h[b][a]).abs() < 1e-12);
                }
            }
        }
    }
}

#[test]
fn adjoint_products_match_the_forward_jacobian() {
    let mut rng = SmallRng::seed_from_u64(37);
    for model in models() {
        for substeps in [1, 3] {
            for _ in 0..30 {
                let (x, u) = random_state(&mut rng);
                let lambda: [f64; NX] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let jac = model.step_jacobian(&x, &u, 0.1, substeps).jac;
                let (xb, ub) = model.rk4_vjp(&x, &u, 0.1, substeps, &lambda);
                for c in 0..NX + NU {
                    let expect: f64 = (0..NX).map(|i| lambda[i] * jac[i][c]).sum();
                    let got = if c < NX { xb[c] } else { ub[c - NX] };
                    assert_close(&format!("(λᵀ∂F)[{c}]"), expect, got, 1e-12);
                }
                let (f, fx, fu) = model.derivative_vjp(&x, &u, &lambda);
                assert_eq!(f, model.f(&x, &u));
                let fd_x: Vec<f64> = (0..NX + NU)
                    .map(|c| {
                        let z = stacked(&x, &u);
                        let g = central(&z, c, 1e-6, |z| {
                            let (x, u) = split(z);
                            let f = model.f(&x, &u);
                            [(0..NX).map(|i| lambda[i] * f[i]).sum::<f64>()]
                        });
                        g[0]
                    })
                    .collect();
                for c in 0..NX + NU {
                    let got = if c < NX { fx[c] } else { fu[c - NX] };
                    assert_close(&format!("(μᵀ∂f)[{c}]"), got, fd_x[c], 1e-6);
                }
            }
        }
    }
}

#[test]
fn fast_step_hessian_equals_the_second_order_dual_reference() {
    let mut rng = SmallRng::seed_from_u64(41);
    for model in models() {
        for substeps in [1, 2] {
            for _ in 0..30 {
                let (x, u) = random_state(&mut rng);
                let lambda: [f64; NX] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let fast = model.step_hessian(&x, &u, 0.1, substeps, &lambda);
                let reference = model.step_hessian_reference(&x, &u, 0.1, substeps, &lambda);
                for a in 0..NZ {
                    for b in 0..NZ {
                        assert_close("H", reference[a][b], fast[a][b], 1e-11);
                    }
                }
            }
        }
    }
}

#[test]
fn a_taped_step_gives_the_same_jacobian_and_hessian_to_the_bit() {
    let mut rng = SmallRng::seed_from_u64(43);
    for model in models() {
        for substeps in [1, 3] {
            let mut tape = StepTape::default();
            for _ in 0..20 {
                let (x, u) = random_state(&mut rng);
                let lambda: [f64; NX] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let plain = model.step_jacobian(&x, &u, 0.1, substeps);
                let taped = model.step_jacobian_taped(&x, &u, 0.1, substeps, &mut tape);
                assert_eq!(plain.value, taped.value);
                assert_eq!(plain.jac, taped.jac);
                let h = model.step_hessian(&x, &u, 0.1, substeps, &lambda);
                assert_eq!(
                    h,
                    model.step_hessian_taped(&x, &u, 0.1, substeps, &lambda, &tape)
                );
                // Another point, or another interval length, is not answered from
                // this tape.
                let (y, v) = random_state(&mut rng);
                assert_eq!(
                    model.step_hessian(&y, &v, 0.1, substeps, &lambda),
                    model.step_hessian_taped(&y, &v, 0.1, substeps, &lambda, &tape)
                );
                assert_eq!(
                    model.step_hessian(&x, &u, 0.05, substeps, &lambda),
                    model.step_hessian_taped(&x, &u, 0.05, substeps, &lambda, &tape)
                );
            }
            // A cleared tape (the model changed) is not used either.
            let (x, u) = random_state(&mut rng);
            let lambda = [0.5; NX];
            model.step_jacobian_taped(&x, &u, 0.1, substeps, &mut tape);
            let other = Model::new(
                model.robot,
                ObjectParams {
                    mu: model.object.mu * 1.5,
                    ..model.object
                },
            );
            tape.clear();
            assert_eq!(
                other.step_hessian(&x, &u, 0.1, substeps, &lambda),
                other.step_hessian_taped(&x, &u, 0.1, substeps, &lambda, &tape)
            );
        }
    }
}

#[test]
fn the_avx2_copies_give_the_baseline_s_numbers_to_the_bit() {
    if !crate::simd::use_avx2() {
        eprintln!("this CPU has no AVX2: only the baseline copies exist to test");
        return;
    }
    let mut rng = SmallRng::seed_from_u64(44);
    for model in models() {
        for _ in 0..50 {
            let (x, u) = random_state(&mut rng);
            let lambda: [f64; NX] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let wide = (
                model.step_jacobian(&x, &u, 0.1, 2),
                model.step_hessian(&x, &u, 0.1, 2, &lambda),
            );
            let base = crate::simd::with_baseline(|| {
                (
                    model.step_jacobian(&x, &u, 0.1, 2),
                    model.step_hessian(&x, &u, 0.1, 2, &lambda),
                )
            });
            assert_eq!(wide.0.value, base.0.value);
            assert_eq!(wide.0.jac, base.0.jac);
            assert_eq!(wide.1, base.1);
        }
    }
}

#[test]
fn push_force_derivatives_match_finite_differences() {
    let mut rng = SmallRng::seed_from_u64(17);
    for model in models() {
        for _ in 0..30 {
            let (x, u) = random_state(&mut rng);
            let z = stacked(&x, &u);
            let (f, g) = model.push_force_gradient(&x, &u);
            assert_close("f_n", f, model.push_force(&x, &u), 1e-14);
            let hess = model.push_force_hessian(&x, &u);
            for (b, &col) in REDUCED.iter().enumerate() {
                let fd = central(&z, col, 1e-6, |z| {
                    let (x, u) = split(z);
                    [model.push_force(&x, &u)]
                });
                assert_close("df_n", g[b], fd[0], 1e-6);
                let fd2 = central(&z, col, 1e-5, |z| {
                    let (x, u) = split(z);
                    model.push_force_gradient(&x, &u).1
                });
                for a in 0..NZ {
                    assert_close("d²f_n", hess[a][b], fd2[a], 1e-6);
                }
            }
        }
    }
}

#[test]
fn pose_cost_derivatives_match_finite_differences() {
    let model = Model::new(RobotParams::default(), ObjectParams::default());
    let mut rng = SmallRng::seed_from_u64(19);
    let goal = [1.0, -0.5, 0.3];
    let cost = |p: [f64; 3]| {
        (p[0] - goal[0]).powi(2) + 2.0 * (p[1] - goal[1]).powi(2) + 0.5 * (p[2] - goal[2]).powi(2)
    };
    for _ in 0..30 {
        let (x, u) = random_state(&mut rng);
        let (value, grad, hess) = pose_function_derivatives(&model, &x, |p| {
            let dx = p[0] - goal[0];
            let dy = p[1] - goal[1];
            let dt = p[2] - goal[2];
            dx * dx + dy * dy * 2.0 + dt * dt * 0.5
        });
        assert!((value - cost(model.object_pose(&x))).abs() < 1e-12);
        let z = stacked(&x, &u);
        for (b, &col) in POSE_INPUTS.iter().enumerate() {
            let fd = central(&z, col, 1e-6, |z| [cost(model.object_pose(&split(z).0))]);
            assert_close("dJ", grad[b], fd[0], 1e-6);
            let first_order = crate::sens::pose_function_gradient(&model, &x, |p| {
                let dx = p[0] - goal[0];
                let dy = p[1] - goal[1];
                let dt = p[2] - goal[2];
                dx * dx + dy * dy * 2.0 + dt * dt * 0.5
            });
            assert_close("dJ (first-order duals)", first_order[b], fd[0], 1e-6);
            let fd2 = central(&z, col, 1e-5, |z| {
                pose_function_derivatives(&model, &split(z).0, |p| {
                    let dx = p[0] - goal[0];
                    let dy = p[1] - goal[1];
                    let dt = p[2] - goal[2];
                    dx * dx + dy * dy * 2.0 + dt * dt * 0.5
                })
                .1
            });
            for a in 0..5 {
                assert_close("d²J", hess[a][b], fd2[a], 1e-6);
            }
        }
    }
}

#[test]
fn object_velocity_is_the_derivative_of_the_object_pose() {
    let mut rng = SmallRng::seed_from_u64(23);
    for model in models() {
        for _ in 0..50 {
            let (x, u) = random_state(&mut rng);
            let h = 1e-6;
            let xp = model.rk4(&x, &u, h, 1);
            let xm = model.rk4(&x, &u, -h, 1);
            let (pp, pm) = (model.object_pose(&xp), model.object_pose(&xm));
            let vel = model.object_velocity(&x);
            for i in 0..3 {
                assert_close("ṗ_o", vel[i], (pp[i] - pm[i]) / (2.0 * h), 1e-6);
            }
        }
    }
}

#[test]
fn adaptive_integrator_matches_a_fine_rk4_reference() {
    let mut rng = SmallRng::seed_from_u64(29);
    let model = Model::new(RobotParams::default(), ObjectParams::default());
    for _ in 0..10 {
        let (x, u) = random_state(&mut rng);
        let accurate = model.integrate(&x, &u, 0.1, 1e-12);
        // RK4's error at 4000 substeps is ~1e-16 per unit: a reference.
        let reference = model.rk4(&x, &u, 0.1, 4000);
        let coarse = model.rk4(&x, &u, 0.1, 1);
        for i in 0..NX {
            assert!(
                (accurate[i] - reference[i]).abs() < 1e-10,
                "state {i}: {} vs {}",
                accurate[i],
                reference[i]
            );
        }
        let coarse_err = (0..NX)
            .map(|i| (coarse[i] - reference[i]).abs())
            .fold(0.0, f64::max);
        assert!(
            coarse_err > 1e-10,
            "the reference must differ from a coarse step"
        );
    }
}

#[test]
fn straight_push_keeps_the_contact_centred() {
    // With φ = d = 0, no turning and symmetric friction, the object moves
    // straight ahead with the robot: q̈ = 0 and f_n = m a + friction.
    let model = Model::new(RobotParams::default(), ObjectParams::default());
    let x: State = [0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0];
    let u: Control = [0.3, 0.0];
    let qdd = model.contact_accelerations(&x, &u);
    assert!(qdd[0].abs() < 1e-12 && qdd[1].abs() < 1e-12);
    let o = ObjectParams::default();
    let friction =
        o.mu * o.mass * crate::params::GRAVITY * (o.friction_steepness * 0.2 / 2.0).tanh();
    assert!((model.push_force(&x, &u) - (o.mass * 0.3 + friction)).abs() < 1e-12);
}

#[test]
fn estimate_recovers_the_state_from_poses_and_twist() {
    let mut rng = SmallRng::seed_from_u64(31);
    for model in models() {
        for _ in 0..100 {
            let (x, _) = random_state(&mut rng);
            let obs = Observation {
                time: 1.0,
                robot: [x[0], x[1], x[2]],
                v: x[3],
                omega: x[4],
                object: model.object_pose(&x),
                object_twist: Some(model.object_velocity(&x)),
            };
            let est = model.estimate(&obs, None);
            assert!(est.separation.abs() < 1e-12);
            for i in 0..NX {
                assert!(
                    (crate::contact::wrap_angle(est.state[i] - x[i])).abs() < 1e-9,
                    "state {i}: {} vs {}",
                    est.state[i],
                    x[i]
                );
            }
            // A robot 5 cm behind the face is reported as separated by 5 cm.
            let mut behind = x;
            behind[0] -= 0.05 * x[2].cos();
            behind[1] -= 0.05 * x[2].sin();
            let mut shifted = obs;
            shifted.robot = [behind[0], behind[1], x[2]];
            let (_, _, sep) = model.contact_coordinates(shifted.robot, obs.object);
            assert!(sep > 0.0);
        }
    }
}

#[test]
fn params_reject_invalid_values_naming_the_field() {
    let o = ObjectParams {
        mass: -1.0,
        ..ObjectParams::default()
    };
    assert_eq!(o.validate().unwrap_err().field, "object.mass");
    let r = RobotParams {
        v_max: f64::NAN,
        ..RobotParams::default()
    };
    assert_eq!(r.validate().unwrap_err().field, "robot.v_max");
    let parsed: Result<ObjectParams, _> = serde_json::from_str(r#"{"mass": 2, "colour": 1}"#);
    assert!(parsed.unwrap_err().to_string().contains("colour"));
    let ok: ObjectParams = serde_json::from_str(r#"{"mass": 2}"#).unwrap();
    assert_eq!(ok.mass, 2.0);
    assert_eq!(ok.width, 0.585);
    assert!((ok.inertia() - 2.0 * (0.386f64.powi(2) + 0.585f64.powi(2)) / 12.0).abs() < 1e-15);
}

#[test]
fn contact_friction_is_checked_against_a_jamming_contact() {
    for (o, field) in [
        (
            ObjectParams {
                contact_mu: 1.5,
                ..ObjectParams::default()
            },
            "object.contact_mu",
        ),
        (
            ObjectParams {
                contact_steepness: 0.0,
                ..ObjectParams::default()
            },
            "object.contact_steepness",
        ),
        // A box that barely resists turning: m μ_c² depth² / 8 > I.
        (
            ObjectParams {
                contact_mu: 0.8,
                inertia: Some(0.004),
                ..ObjectParams::default()
            },
            "object.contact_mu",
        ),
    ] {
        let e = o.validate().unwrap_err();
        assert_eq!(e.field, field, "{o:?}");
        assert!(!e.reason.contains("  "), "{}", e.reason);
    }
    let grippy = ObjectParams {
        contact_mu: 1.0,
        ..ObjectParams::default()
    };
    assert!(
        grippy.validate().is_ok(),
        "the paper's box takes any μ_c ≤ 1"
    );
}

#[test]
fn contact_friction_drags_the_box_along_the_robot_s_slide_and_dissipates() {
    // The robot slides along the face (ḋ > 0) while pushing: with friction
    // the box is dragged the same way, so d grows more slowly than without.
    let free = Model::new(RobotParams::default(), ObjectParams::default());
    let grippy = Model::new(
        RobotParams::default(),
        ObjectParams {
            contact_mu: 0.5,
            ..ObjectParams::default()
        },
    );
    let x = [0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.05, 0.0, 0.1];
    let u = [0.3, 0.0];
    let [_, d_free] = free.contact_accelerations(&x, &u);
    let [_, d_grippy] = grippy.contact_accelerations(&x, &u);
    assert!(free.push_force(&x, &u) > 0.0);
    assert!(d_grippy < d_free, "{d_grippy} against {d_free}");
    // With μ_c = 0 the contact's steepness changes nothing.
    let zero = Model::new(
        RobotParams::default(),
        ObjectParams {
            contact_steepness: 5.0,
            ..ObjectParams::default()
        },
    );
    assert_eq!(zero.derivative(&x, &u), free.derivative(&x, &u));
}
