//! The rapier3d simulation of [`super::PhysicsPlant`] (module doc: [`super`]).

use freepush_model::params::{check_range, GRAVITY};
use freepush_model::{Model, ObjectParams, Observation, ParamError, RobotParams, State};
use rapier3d::prelude::*;

use super::{ContactFriction, FloorFriction, PhysicsSettings};
use crate::Plant;

/// Collision groups: the floor touches only the box, the robot only the box.
const FLOOR_GROUP: Group = Group::GROUP_1;
const BOX_GROUP: Group = Group::GROUP_2;
const ROBOT_GROUP: Group = Group::GROUP_3;
/// Half-extent of the floor cuboid, m (horizontal) and its thickness.
const FLOOR_HALF_EXTENT: f32 = 500.0;
const FLOOR_HALF_THICKNESS: f32 = 0.5;

/// The robot's kinematic state, in f64.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RobotState {
    pose: [f64; 3],
    v: f64,
    omega: f64,
}

/// A rigid-body simulation of the robot pushing the box.
pub struct PhysicsPlant {
    world: PhysicsWorld,
    robot_body: RigidBodyHandle,
    box_body: RigidBodyHandle,
    robot_collider: ColliderHandle,
    box_collider: ColliderHandle,
    floor_collider: ColliderHandle,
    robot: RobotState,
    robot_params: RobotParams,
    object: ObjectParams,
    settings: PhysicsSettings,
    /// Box yaw, unwrapped (continuous across ±π), rad.
    box_yaw: f64,
    substeps: usize,
    dt: f64,
    time: f64,
    /// Sweeps of the last exact friction solve (diagnostics).
    friction_sweeps: usize,
}

impl std::fmt::Debug for PhysicsPlant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PhysicsPlant")
            .field("robot", &self.robot)
            .field("object", &self.observe().object)
            .field("settings", &self.settings)
            .field("substeps", &self.substeps)
            .field("dt", &self.dt)
            .field("time", &self.time)
            .finish_non_exhaustive()
    }
}

fn robot_pose3(pose: &[f64; 3]) -> Pose {
    Pose::from_parts(
        Vector::new(pose[0] as f32, pose[1] as f32, 0.0),
        Rotation::from_rotation_z(pose[2] as f32),
    )
}

/// Wraps an angle to `(-π, π]`.
fn wrap(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

impl PhysicsPlant {
    /// A scene laid out from the model state `start`
    /// (`[x_r, y_r, θ_r, v_r, ω_r, φ, d, φ̇, ḋ]`): the robot at its pose with
    /// its speed and turn rate, the box in contact at `(φ, d)` with the
    /// world velocity those rates give, resting on the floor. Each
    /// [`Plant::step`] lasts `dt` (range [0.001, 10] s).
    pub fn new(
        robot: &RobotParams,
        object: &ObjectParams,
        settings: &PhysicsSettings,
        start: &State,
        dt: f64,
    ) -> Result<Self, ParamError> {
        robot.validate()?;
        object.validate()?;
        settings.validate()?;
        check_range("dt", dt, 1e-3, 10.0)?;
        if let Some(i) = start.iter().position(|x| !x.is_finite()) {
            return Err(ParamError::new(
                "start",
                format!("component {i} must be finite, got {}", start[i]),
            ));
        }
        let model = Model::new(*robot, *object);
        let object_pose = model.object_pose(start);
        let object_vel = model.object_velocity(start);

        let mut world = PhysicsWorld {
            gravity: Vector::new(0.0, 0.0, -GRAVITY as f32),
            ..PhysicsWorld::default()
        };
        let substeps = (dt / settings.timestep - 1e-9).ceil().max(1.0) as usize;
        let ip = &mut world.integration_parameters;
        ip.dt = (dt / substeps as f64) as f32;
        ip.num_solver_iterations = settings.solver_iterations as usize;
        ip.friction_model = match settings.floor_friction {
            FloorFriction::RapierTwist => FrictionModel::Simplified,
            FloorFriction::Exact | FloorFriction::RapierCoulomb => FrictionModel::Coulomb,
        };
        // Re-computing contacts every step costs little here and keeps the
        // robot's contact exact while it slides along the face.
        ip.contact_recycling = false;

        let h = settings.box_height as f32;
        let floor_mu = match settings.floor_friction {
            FloorFriction::Exact => 0.0,
            FloorFriction::RapierCoulomb | FloorFriction::RapierTwist => object.mu as f32,
        };
        let floor_body = world
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(Vector::new(
                0.0,
                0.0,
                -FLOOR_HALF_THICKNESS,
            )));
        let floor_collider = world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(FLOOR_HALF_EXTENT, FLOOR_HALF_EXTENT, FLOOR_HALF_THICKNESS)
                .friction(floor_mu)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .restitution(0.0)
                .collision_groups(InteractionGroups::new(
                    FLOOR_GROUP,
                    BOX_GROUP,
                    InteractionTestMode::And,
                )),
            floor_body,
            &mut world.bodies,
        );

        let mut box_builder = RigidBodyBuilder::dynamic()
            .translation(Vector::new(
                object_pose[0] as f32,
                object_pose[1] as f32,
                h / 2.0,
            ))
            .rotation(Vector::Z * object_pose[2] as f32)
            .linvel(Vector::new(object_vel[0] as f32, object_vel[1] as f32, 0.0))
            .angvel(Vector::Z * object_vel[2] as f32)
            .can_sleep(false);
        if settings.lock_tilt {
            box_builder = box_builder.enabled_rotations(false, false, true);
        }
        let box_body = world.bodies.insert(box_builder);
        let (a, b) = (object.depth as f32, object.width as f32);
        let m = object.mass as f32;
        let inertia = Vector::new(
            m * (b * b + h * h) / 12.0,
            m * (a * a + h * h) / 12.0,
            object.inertia() as f32,
        );
        let box_collider = world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(a / 2.0, b / 2.0, h / 2.0)
                .mass_properties(MassProperties::new(Vector::ZERO, m, inertia))
                .friction(1.0)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .restitution(0.0)
                .collision_groups(InteractionGroups::new(
                    BOX_GROUP,
                    FLOOR_GROUP | ROBOT_GROUP,
                    InteractionTestMode::And,
                )),
            box_body,
            &mut world.bodies,
        );

        let robot_state = RobotState {
            pose: [start[0], start[1], start[2]],
            v: start[3],
            omega: start[4],
        };
        let robot_body = world.bodies.insert(
            RigidBodyBuilder::kinematic_position_based()
                .pose(robot_pose3(&robot_state.pose))
                .can_sleep(false),
        );
        let robot_collider = world.colliders.insert_with_parent(
            // Parry's cylinder axis is y: turn it up.
            ColliderBuilder::cylinder(0.4 * h, robot.radius as f32)
                .translation(Vector::new(0.0, 0.0, h / 2.0))
                .rotation(Vector::X * std::f32::consts::FRAC_PI_2)
                .friction(settings.contact_mu as f32)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .restitution(0.0)
                .collision_groups(InteractionGroups::new(
                    ROBOT_GROUP,
                    BOX_GROUP,
                    InteractionTestMode::And,
                )),
            robot_body,
            &mut world.bodies,
        );

        Ok(Self {
            world,
            robot_body,
            box_body,
            robot_collider,
            box_collider,
            floor_collider,
            robot: robot_state,
            robot_params: *robot,
            object: *object,
            settings: *settings,
            box_yaw: object_pose[2],
            substeps,
            dt,
            time: 0.0,
            friction_sweeps: 0,
        })
    }

    /// Physics steps per control period.
    pub fn substeps(&self) -> usize {
        self.substeps
    }

    pub fn settings(&self) -> &PhysicsSettings {
        &self.settings
    }

    /// The effective friction coefficients rapier uses for the robot-box
    /// and box-floor contacts (after the last step).
    pub fn contact_friction(&self) -> ContactFriction {
        let of = |c1, c2| {
            let pair = self.world.narrow_phase.contact_pair(c1, c2)?;
            let PairContacts::Rigid(rigid) = &pair.contacts else {
                return None;
            };
            rigid
                .solver_manifolds()
                .iter()
                .find(|m| !m.data.solver_contacts.is_empty())
                .map(|m| f64::from(m.data.friction))
        };
        ContactFriction {
            robot_box: of(self.robot_collider, self.box_collider),
            box_floor: of(self.box_collider, self.floor_collider),
        }
    }

    /// The floor's total normal force on the box over the last physics
    /// step, N (`m g` at rest).
    pub fn floor_normal_force(&self) -> f64 {
        let h = f64::from(self.world.integration_parameters.dt);
        self.floor_points().iter().map(|p| p.1).sum::<f64>() / h
    }

    /// Height of the box centre above the floor, m (half the box height at
    /// rest, less the contact's settling of some 0.02 mm).
    pub fn box_elevation(&self) -> f64 {
        f64::from(self.world.bodies[self.box_body].translation().z)
    }

    /// The box's tilt: the angle between its z axis and the vertical, rad.
    pub fn box_tilt(&self) -> f64 {
        let up = *self.world.bodies[self.box_body].rotation() * Vector::Z;
        // atan2 rather than acos: exact near zero in f32.
        f64::from(up.x)
            .hypot(f64::from(up.y))
            .atan2(f64::from(up.z))
    }

    /// Sweeps the last exact floor-friction solve took (0 when the box
    /// did not touch the floor or another [`FloorFriction`] is in use).
    pub fn friction_sweeps(&self) -> usize {
        self.friction_sweeps
    }

    /// The box's floor contact points of the last step that carried load:
    /// world position and normal impulse, N s.
    fn floor_points(&self) -> Vec<(Vector, f64)> {
        let Some(pair) = self
            .world
            .narrow_phase
            .contact_pair(self.box_collider, self.floor_collider)
        else {
            return Vec::new();
        };
        let PairContacts::Rigid(rigid) = &pair.contacts else {
            return Vec::new();
        };
        let box_is_first = pair.collider1 == self.box_collider;
        let pose = self.world.colliders[self.box_collider].position();
        rigid
            .solver_manifolds()
            .iter()
            .flat_map(|m| m.points.iter())
            .filter(|p| p.data.impulse > 0.0)
            .map(|p| {
                let local = if box_is_first { p.local_p1 } else { p.local_p2 };
                (pose.transform_point(local), f64::from(p.data.impulse))
            })
            .collect()
    }

    /// Applies the floor's Coulomb friction impulse for one physics step
    /// of length `h` to the box ([`FloorFriction::Exact`]).
    fn apply_floor_friction(&mut self, h: f64) {
        let mut loads = self.floor_points();
        let body = &self.world.bodies[self.box_body];
        let com = body.center_of_mass();
        if loads.is_empty() {
            // No load computed yet (the first step): the weight on the four
            // bottom corners, if the box rests on the floor.
            if self.box_elevation() > 0.5 * self.settings.box_height + 1e-3 {
                self.friction_sweeps = 0;
                return;
            }
            let pose = self.world.colliders[self.box_collider].position();
            let (a, b, c) = (
                self.object.depth as f32 / 2.0,
                self.object.width as f32 / 2.0,
                self.settings.box_height as f32 / 2.0,
            );
            let share = self.object.mass * GRAVITY * h / 4.0;
            loads = [(a, b), (a, -b), (-a, b), (-a, -b)]
                .into_iter()
                .map(|(x, y)| (pose.transform_point(Vector::new(x, y, -c)), share))
                .collect();
        }
        let lv = body.linvel();
        let v = [f64::from(lv.x), f64::from(lv.y), f64::from(body.angvel().z)];
        let offsets: Vec<[f64; 2]> = loads
            .iter()
            .map(|(p, _)| [f64::from(p.x - com.x), f64::from(p.y - com.y)])
            .collect();
        let normal: Vec<f64> = loads.iter().map(|l| l.1).collect();
        let normal = spread_load(&offsets, &normal, self.settings.lock_tilt);
        let points: Vec<FloorPoint> = offsets
            .iter()
            .zip(&normal)
            .map(|(&r, n)| FloorPoint {
                r,
                bound: self.object.mu * n,
            })
            .collect();
        let (impulses, sweeps) =
            coulomb_friction(v, self.object.mass, self.object.inertia(), &points);
        self.friction_sweeps = sweeps;
        let body = &mut self.world.bodies[self.box_body];
        for ((point, _), p) in loads.iter().zip(&impulses) {
            body.apply_impulse_at_point(Vector::new(p[0] as f32, p[1] as f32, 0.0), *point, true);
        }
    }

    /// One physics step of length `h`, the robot accelerating at `(a, α)`
    /// from its current velocities.
    fn substep(&mut self, h: f64, a: f64, alpha: f64) {
        if self.settings.floor_friction == FloorFriction::Exact {
            self.apply_floor_friction(h);
        }
        let RobotState { pose, v, omega } = self.robot;
        // Heading is quadratic in time; position by Simpson's rule.
        let theta_at = |t: f64| pose[2] + omega * t + 0.5 * alpha * t * t;
        let vel = |t: f64| {
            let (s, c) = theta_at(t).sin_cos();
            let speed = v + a * t;
            [speed * c, speed * s]
        };
        let (v0, vm, v1) = (vel(0.0), vel(h / 2.0), vel(h));
        let next = [
            pose[0] + h / 6.0 * (v0[0] + 4.0 * vm[0] + v1[0]),
            pose[1] + h / 6.0 * (v0[1] + 4.0 * vm[1] + v1[1]),
            theta_at(h),
        ];
        self.world.bodies[self.robot_body].set_next_kinematic_position(robot_pose3(&next));
        self.world.step();
        self.robot = RobotState {
            pose: next,
            v: v + a * h,
            omega: omega + alpha * h,
        };
        let raw = self.raw_box_yaw();
        self.box_yaw += wrap(raw - self.box_yaw);
    }

    /// The box's yaw in `(-π, π]`: the heading of its x axis.
    fn raw_box_yaw(&self) -> f64 {
        let x = *self.world.bodies[self.box_body].rotation() * Vector::X;
        f64::from(x.y).atan2(f64::from(x.x))
    }
}

impl Plant for PhysicsPlant {
    fn step(&mut self, v: f64, omega: f64) {
        let p = self.robot_params;
        let a = ((v - self.robot.v) / self.dt).clamp(-p.a_max, p.a_max);
        let alpha = ((omega - self.robot.omega) / self.dt).clamp(-p.xi_max, p.xi_max);
        let (v0, w0) = (self.robot.v, self.robot.omega);
        let h = self.dt / self.substeps as f64;
        for _ in 0..self.substeps {
            self.substep(h, a, alpha);
        }
        // Exact end velocities, free of the substeps' rounding.
        self.robot.v = v0 + a * self.dt;
        self.robot.omega = w0 + alpha * self.dt;
        self.time += self.dt;
    }

    fn observe(&self) -> Observation {
        let body = &self.world.bodies[self.box_body];
        let p = body.translation();
        let lv = body.linvel();
        let av = body.angvel();
        Observation {
            time: self.time,
            robot: self.robot.pose,
            v: self.robot.v,
            omega: self.robot.omega,
            object: [f64::from(p.x), f64::from(p.y), self.box_yaw],
            object_twist: Some([f64::from(lv.x), f64::from(lv.y), f64::from(av.z)]),
        }
    }

    fn time(&self) -> f64 {
        self.time
    }

    fn dt(&self) -> f64 {
        self.dt
    }
}

/// The smoothest normal loads at the points `r` (planar offsets from the
/// centre of mass) with the total and the centre of pressure of `loads`,
/// or centred on the centre of mass when `centred`: `N_i = c · [1, r_x,
/// r_y]`, the least-squares loads with those three resultants.
///
/// Four points carrying a rigid box are statically indeterminate, so
/// rapier's split of the weight among them is arbitrary (a few percent
/// uneven), and an uneven split turns a box that slides straight. A
/// locked tilt carries the tipping moments, so the loads are centred (the
/// model's `m g / 4` per corner); a free tilt keeps rapier's centre of
/// pressure, which its moment balance does determine. Where the smooth
/// loads would pull (a point with `N_i < 0`), or fewer than three points
/// span the plane, rapier's loads are kept.
fn spread_load(r: &[[f64; 2]], loads: &[f64], centred: bool) -> Vec<f64> {
    let total: f64 = loads.iter().sum();
    if r.len() < 3 || total <= 0.0 {
        return loads.to_vec();
    }
    let moment = if centred {
        [0.0, 0.0]
    } else {
        r.iter().zip(loads).fold([0.0, 0.0], |m, (ri, n)| {
            [m[0] + n * ri[0], m[1] + n * ri[1]]
        })
    };
    // Normal equations A c = [total, m_x, m_y], A = Σ [1 x y]ᵀ [1 x y].
    let mut a = [[0.0; 3]; 3];
    for ri in r {
        let f = [1.0, ri[0], ri[1]];
        for j in 0..3 {
            for k in 0..3 {
                a[j][k] += f[j] * f[k];
            }
        }
    }
    let Some(c) = solve3(a, [total, moment[0], moment[1]]) else {
        return loads.to_vec();
    };
    let spread: Vec<f64> = r
        .iter()
        .map(|ri| c[0] + c[1] * ri[0] + c[2] * ri[1])
        .collect();
    if spread.iter().any(|&n| n < 0.0) {
        loads.to_vec()
    } else {
        spread
    }
}

/// Solves the 3×3 system `a x = b` by Cramer's rule; `None` when `a` is
/// (nearly) singular.
fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    let scale: f64 = a.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max);
    if d.abs() <= 1e-12 * scale * scale * scale {
        return None;
    }
    Some(std::array::from_fn(|col| {
        let mut m = a;
        for row in 0..3 {
            m[row][col] = b[row];
        }
        det(m) / d
    }))
}

/// A point where the box touches the floor: its offset from the box's
/// centre of mass in the world frame, m, and the bound `μ N h` on its
/// friction impulse, N s.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FloorPoint {
    r: [f64; 2],
    bound: f64,
}

/// Most sweeps of [`coulomb_friction`] and its relative tolerance.
const FRICTION_MAX_SWEEPS: usize = 500;
const FRICTION_TOLERANCE: f64 = 1e-10;

/// Implicit Coulomb friction on a planar rigid body (mass `m`, yaw inertia
/// `inertia`) with velocity `v = [v_x, v_y, ω]`: the impulses `p_i` on the
/// body at `points`, `|p_i| ≤ bound_i`, that make the velocity after them,
/// `V⁺ = v + M⁻¹ Σ J_iᵀ p_i`, the minimiser of
/// `½ |V⁺ - v|²_M + Σ bound_i |J_i V⁺|` (`J_i V` the velocity of point
/// `i`): each point either sticks (`J_i V⁺ = 0`) or slides with
/// `p_i = -bound_i J_i V⁺ / |J_i V⁺|`, maximal dissipation.
///
/// Block coordinate descent on the dual, each 2×2 block solved exactly
/// (a trust-region subproblem: `p = -(K + ν I)⁻¹ u₀` with `|p| = bound`);
/// it converges to the minimiser because every block is strictly convex.
/// Returns the impulses and the sweeps taken.
fn coulomb_friction(
    v: [f64; 3],
    m: f64,
    inertia: f64,
    points: &[FloorPoint],
) -> (Vec<[f64; 2]>, usize) {
    let mut p = vec![[0.0; 2]; points.len()];
    let total: f64 = points.iter().map(|q| q.bound).sum();
    if total <= 0.0 {
        return (p, 0);
    }
    let mut w = v;
    let (im, ii) = (1.0 / m, 1.0 / inertia);
    // K_i = J_i M⁻¹ J_iᵀ with J_i = [[1, 0, -r_y], [0, 1, r_x]].
    let ks: Vec<[f64; 3]> = points
        .iter()
        .map(|q| {
            let [rx, ry] = q.r;
            [im + ry * ry * ii, -rx * ry * ii, im + rx * rx * ii]
        })
        .collect();
    let mut sweeps = 0;
    while sweeps < FRICTION_MAX_SWEEPS {
        sweeps += 1;
        let mut change = 0.0;
        for (i, q) in points.iter().enumerate() {
            let [rx, ry] = q.r;
            let [k11, k12, k22] = ks[i];
            let u = [w[0] - w[2] * ry, w[1] + w[2] * rx];
            // The point's velocity without its own impulse.
            let u0 = [
                u[0] - (k11 * p[i][0] + k12 * p[i][1]),
                u[1] - (k12 * p[i][0] + k22 * p[i][1]),
            ];
            let new = friction_block([k11, k12, k22], u0, q.bound);
            let dp = [new[0] - p[i][0], new[1] - p[i][1]];
            w[0] += im * dp[0];
            w[1] += im * dp[1];
            w[2] += ii * (rx * dp[1] - ry * dp[0]);
            change += dp[0].abs() + dp[1].abs();
            p[i] = new;
        }
        if change <= FRICTION_TOLERANCE * total {
            break;
        }
    }
    (p, sweeps)
}

/// The impulse `p`, `|p| ≤ bound`, minimising `½ pᵀ K p + pᵀ u₀` for the
/// symmetric positive definite `K = [[k11, k12], [k12, k22]]`: `-K⁻¹ u₀`
/// when inside the disc (the point sticks), else `-(K + ν I)⁻¹ u₀` on
/// its rim, which opposes the point's resulting slip `u₀ + K p = -ν p`.
fn friction_block(k: [f64; 3], u0: [f64; 2], bound: f64) -> [f64; 2] {
    let [k11, k12, k22] = k;
    let solve = |nu: f64| {
        let (a, d) = (k11 + nu, k22 + nu);
        let det = a * d - k12 * k12;
        [
            -(d * u0[0] - k12 * u0[1]) / det,
            -(a * u0[1] - k12 * u0[0]) / det,
        ]
    };
    let norm = |x: [f64; 2]| x[0].hypot(x[1]);
    let stick = solve(0.0);
    if norm(stick) <= bound {
        return stick;
    }
    // |p(ν)| falls from above `bound` at ν = 0 to below it at ν_hi.
    let (mut lo, mut hi) = (0.0, norm(u0) / bound);
    // Newton on f(ν) = 1/|p(ν)| - 1/bound (nearly linear), kept in the
    // bracket by bisection.
    let mut nu = 0.0;
    for _ in 0..60 {
        let x = solve(nu);
        let n = norm(x);
        let f = 1.0 / n - 1.0 / bound;
        if (n - bound).abs() <= 1e-13 * bound {
            break;
        }
        if f < 0.0 {
            lo = nu;
        } else {
            hi = nu;
        }
        // f'(ν) = xᵀ (K + ν I)⁻¹ x / |x|³.
        let (a, d) = (k11 + nu, k22 + nu);
        let det = a * d - k12 * k12;
        let y = [(d * x[0] - k12 * x[1]) / det, (a * x[1] - k12 * x[0]) / det];
        let df = (x[0] * y[0] + x[1] * y[1]) / (n * n * n);
        let next = nu - f / df;
        nu = if next > lo && next < hi {
            next
        } else {
            0.5 * (lo + hi)
        };
    }
    let x = solve(nu);
    // Exactly on the rim.
    let scale = bound / norm(x);
    [x[0] * scale, x[1] * scale]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::{Rng, SeedableRng};

    /// The primal objective `½ |W - v|²_M + Σ bound_i |J_i W|`.
    fn objective(w: [f64; 3], v: [f64; 3], m: f64, inertia: f64, pts: &[FloorPoint]) -> f64 {
        let kinetic = 0.5
            * (m * ((w[0] - v[0]).powi(2) + (w[1] - v[1]).powi(2))
                + inertia * (w[2] - v[2]).powi(2));
        kinetic
            + pts
                .iter()
                .map(|q| q.bound * (w[0] - w[2] * q.r[1]).hypot(w[1] + w[2] * q.r[0]))
                .sum::<f64>()
    }

    fn after(v: [f64; 3], m: f64, inertia: f64, pts: &[FloorPoint], p: &[[f64; 2]]) -> [f64; 3] {
        let mut w = v;
        for (q, pi) in pts.iter().zip(p) {
            w[0] += pi[0] / m;
            w[1] += pi[1] / m;
            w[2] += (q.r[0] * pi[1] - q.r[1] * pi[0]) / inertia;
        }
        w
    }

    fn corners(bound: f64) -> Vec<FloorPoint> {
        [
            (0.193, 0.2925),
            (0.193, -0.2925),
            (-0.193, 0.2925),
            (-0.193, -0.2925),
        ]
        .into_iter()
        .map(|(x, y)| FloorPoint { r: [x, y], bound })
        .collect()
    }

    #[test]
    fn the_block_solve_sticks_inside_the_disc_and_opposes_the_slip_on_its_rim() {
        let k = [2.0, 0.7, 0.9];
        let u0 = [0.3, -0.2];
        let p = friction_block(k, u0, 10.0);
        let slip = [
            u0[0] + k[0] * p[0] + k[1] * p[1],
            u0[1] + k[1] * p[0] + k[2] * p[1],
        ];
        assert!(
            slip[0].abs() < 1e-12 && slip[1].abs() < 1e-12,
            "sticks: {slip:?}"
        );
        let p = friction_block(k, u0, 0.05);
        let slip = [
            u0[0] + k[0] * p[0] + k[1] * p[1],
            u0[1] + k[1] * p[0] + k[2] * p[1],
        ];
        assert!((p[0].hypot(p[1]) - 0.05).abs() < 1e-12);
        // p = -slip / ν: antiparallel.
        let cross = p[0] * slip[1] - p[1] * slip[0];
        let dot = p[0] * slip[0] + p[1] * slip[1];
        assert!(cross.abs() < 1e-12 && dot < 0.0, "p {p:?}, slip {slip:?}");
    }

    #[test]
    fn friction_is_the_minimiser_of_the_implicit_step() {
        let (m, inertia) = (1.5, 0.0614);
        let mut rng = SmallRng::seed_from_u64(5);
        for case in 0..200 {
            let v = [
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-3.0..3.0),
            ];
            let bound = rng.random_range(0.0..0.02);
            let pts = corners(bound);
            let (p, sweeps) = coulomb_friction(v, m, inertia, &pts);
            assert!(sweeps < FRICTION_MAX_SWEEPS, "case {case}: no convergence");
            let w = after(v, m, inertia, &pts, &p);
            let best = objective(w, v, m, inertia, &pts);
            for _ in 0..50 {
                let e = 1e-4;
                let dw = [
                    w[0] + rng.random_range(-e..e),
                    w[1] + rng.random_range(-e..e),
                    w[2] + rng.random_range(-10.0 * e..10.0 * e),
                ];
                let other = objective(dw, v, m, inertia, &pts);
                assert!(other >= best - 1e-12, "case {case}: {other} < {best}");
            }
            for (q, pi) in pts.iter().zip(&p) {
                assert!(pi[0].hypot(pi[1]) <= q.bound * (1.0 + 1e-9));
            }
        }
    }

    #[test]
    fn friction_stops_slow_boxes_and_slows_fast_ones_by_mu_n() {
        let (m, inertia) = (1.5, 0.0614);
        // Slow: enough friction to stop it in this step.
        let v = [0.01, -0.02, 0.05];
        let (p, _) = coulomb_friction(v, m, inertia, &corners(1.0));
        let w = after(v, m, inertia, &corners(1.0), &p);
        assert!(w.iter().all(|x| x.abs() < 1e-9), "{w:?}");
        // Fast and straight: every corner pulls back with its full bound.
        let v = [0.5, 0.0, 0.0];
        let b = 0.4 * 1.5 * 9.81 / 4.0 / 240.0;
        let (p, _) = coulomb_friction(v, m, inertia, &corners(b));
        for pi in &p {
            assert!((pi[0] + b).abs() < 1e-12 && pi[1].abs() < 1e-12, "{pi:?}");
        }
        // No load, no friction.
        let (p, sweeps) = coulomb_friction(v, m, inertia, &corners(0.0));
        assert_eq!((p, sweeps), (vec![[0.0; 2]; 4], 0));
    }

    #[test]
    fn loads_spread_smoothly_with_the_same_resultants() {
        let r: Vec<[f64; 2]> = corners(0.0).iter().map(|q| q.r).collect();
        let uneven = [3.62, 3.63, 3.83, 3.63];
        let total: f64 = uneven.iter().sum();
        let centred = spread_load(&r, &uneven, true);
        for n in &centred {
            assert!((n - total / 4.0).abs() < 1e-12, "{centred:?}");
        }
        let kept = spread_load(&r, &uneven, false);
        let moment = |n: &[f64], i: usize| n.iter().zip(&r).map(|(n, r)| n * r[i]).sum::<f64>();
        assert!((kept.iter().sum::<f64>() - total).abs() < 1e-12);
        for i in 0..2 {
            assert!((moment(&kept, i) - moment(&uneven, i)).abs() < 1e-12);
        }
        // Front-heavy loads stay front-heavy, and the two front corners
        // (and the two rear ones) now share equally: no twist from the split.
        let front = spread_load(&r, &[5.0, 5.1, 2.3, 2.2], false);
        assert!(front[0] > front[2]);
        assert!((front[0] - front[1]).abs() < 0.2 && (front[2] - front[3]).abs() < 0.2);
        // Two points (an edge) keep rapier's loads.
        assert_eq!(spread_load(&r[..2], &[1.0, 2.0], true), vec![1.0, 2.0]);
    }
}
