//! From what a robot stack measures (robot and object poses, velocities) to
//! the model state: the contact coordinates `φ, d`, their rates, and how far
//! the measured poses are from the contact the model assumes.

use crate::dynamics::Model;
use crate::state::State;

/// One measurement of the robot and the object in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Seconds, on the client's clock (only differences are used).
    pub time: f64,
    /// Robot pose `[x, y, θ]`.
    pub robot: [f64; 3],
    /// Robot forward speed and turn rate.
    pub v: f64,
    pub omega: f64,
    /// Object pose `[x, y, θ]`.
    pub object: [f64; 3],
    /// Object twist `[ẋ, ẏ, θ̇]` in the world frame, when measured.
    pub object_twist: Option<[f64; 3]>,
}

/// The model state derived from an observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactEstimate {
    pub state: State,
    /// How far the robot centre is behind the position contact requires,
    /// along the face normal, m: positive when separated, negative when
    /// the measured poses overlap.
    pub separation: f64,
    /// Whether `φ̇, ḋ` came from a measured twist, a finite difference of two
    /// observations, or were set to zero (first observation, no twist).
    pub rates: RateSource,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateSource {
    Twist,
    FiniteDifference,
    Zero,
}

/// Gain of the first-order filter on rates derived from consecutive poses
/// (1 would be the raw difference). 0.5 halves the noise a pose's jitter
/// puts into `φ̇, ḋ` at one period of lag; on the physics plant with 2 mm /
/// 0.5° pose noise it took the solver from 5-7 to 3-5 iterations a step and
/// reached 9 of 13 goals against 8 (docs/decisions/rate-filter.md).
pub const RATE_FILTER_GAIN: f64 = 0.5;

/// Wraps an angle to `(-π, π]`.
pub fn wrap_angle(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

impl Model {
    /// Whether the poses of `estimate` are not the contact the model
    /// assumes: the robot centre more than `tolerance` behind (or into) the
    /// pushed face's line, or beyond the face's ends by more than
    /// `tolerance` (on the face's line but beside the box, nothing is
    /// pushed).
    pub fn contact_lost(&self, estimate: &ContactEstimate, tolerance: f64) -> bool {
        let d = estimate.state[crate::state::ix::D];
        estimate.separation.abs() > tolerance || d.abs() > self.object.width / 2.0 + tolerance
    }

    /// Contact coordinates `(φ, d, separation)` from the two poses.
    pub fn contact_coordinates(&self, robot: [f64; 3], object: [f64; 3]) -> (f64, f64, f64) {
        let phi = wrap_angle(object[2] - robot[2]);
        let (sin_o, cos_o) = object[2].sin_cos();
        let e = [robot[0] - object[0], robot[1] - object[1]];
        // Robot centre in the object frame; in contact it is (-s, d).
        let ex = cos_o * e[0] + sin_o * e[1];
        let ey = -sin_o * e[0] + cos_o * e[1];
        (phi, ey, -self.s - ex)
    }

    /// The state for `obs`; `previous` (the last observation and its
    /// estimate) gives the rates by finite difference when no twist is
    /// measured.
    pub fn estimate(
        &self,
        obs: &Observation,
        previous: Option<(&Observation, &ContactEstimate)>,
    ) -> ContactEstimate {
        let (phi, d, separation) = self.contact_coordinates(obs.robot, obs.object);
        let (phi_dot, d_dot, rates) = if let Some(tw) = obs.object_twist {
            let (sin_o, cos_o) = obs.object[2].sin_cos();
            let psi_dot = tw[2];
            let e = [obs.robot[0] - obs.object[0], obs.robot[1] - obs.object[1]];
            let ed = [
                obs.v * obs.robot[2].cos() - tw[0],
                obs.v * obs.robot[2].sin() - tw[1],
            ];
            // d = t·e with t = [-sin ψ, cos ψ], n = [cos ψ, sin ψ]; ṫ = -ψ̇ n.
            let n_e = cos_o * e[0] + sin_o * e[1];
            let t_ed = -sin_o * ed[0] + cos_o * ed[1];
            (
                psi_dot - obs.omega,
                -psi_dot * n_e + t_ed,
                RateSource::Twist,
            )
        } else if let Some((prev, est)) = previous.filter(|(p, _)| obs.time > p.time) {
            let dt = obs.time - prev.time;
            let fd = [wrap_angle(phi - est.state[5]) / dt, (d - est.state[6]) / dt];
            // A difference of two noisy poses is a noisy rate (2 mm of pose
            // noise is ~3 cm/s at 10 Hz); after the first one, smooth it.
            let [phi_dot, d_dot] = if est.rates == RateSource::FiniteDifference {
                [
                    est.state[7] + RATE_FILTER_GAIN * (fd[0] - est.state[7]),
                    est.state[8] + RATE_FILTER_GAIN * (fd[1] - est.state[8]),
                ]
            } else {
                fd
            };
            (phi_dot, d_dot, RateSource::FiniteDifference)
        } else {
            (0.0, 0.0, RateSource::Zero)
        };
        ContactEstimate {
            state: [
                obs.robot[0],
                obs.robot[1],
                obs.robot[2],
                obs.v,
                obs.omega,
                phi,
                d,
                phi_dot,
                d_dot,
            ],
            separation,
            rates,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::RATE_FILTER_GAIN;
    use crate::{Model, ObjectParams, Observation, RobotParams};

    #[test]
    fn rates_from_poses_follow_a_steady_slide_and_smooth_jitter() {
        let m = Model::new(RobotParams::default(), ObjectParams::default());
        let s = m.object.depth / 2.0 + m.robot.radius;
        // The robot slides along the face at 0.1 m/s (d grows), box still.
        let obs = |t: f64, jitter: f64| Observation {
            time: t,
            robot: [-s, 0.1 * t + jitter, 0.0],
            v: 0.0,
            omega: 0.0,
            object: [0.0, 0.0, 0.0],
            object_twist: None,
        };
        let mut prev: Option<(Observation, crate::ContactEstimate)> = None;
        for k in 0..10 {
            let o = obs(0.1 * k as f64, 0.0);
            let e = m.estimate(&o, prev.as_ref().map(|(o, e)| (o, e)));
            if k > 0 {
                assert!((e.state[8] - 0.1).abs() < 1e-9, "ḋ = {}", e.state[8]);
            }
            prev = Some((o, e));
        }
        // One 2 mm jump moves the rate by half of what the raw difference
        // would (0.02 m/s instead of 0.04).
        let o = obs(1.0, 0.002);
        let e = m.estimate(&o, prev.as_ref().map(|(o, e)| (o, e)));
        assert!(
            (e.state[8] - (0.1 + RATE_FILTER_GAIN * 0.02)).abs() < 1e-9,
            "{}",
            e.state[8]
        );
    }

    #[test]
    fn contact_needs_the_face_under_the_robot() {
        let m = Model::new(RobotParams::default(), ObjectParams::default());
        let s = m.object.depth / 2.0 + m.robot.radius;
        let obs = |y: f64, gap: f64| Observation {
            time: 0.0,
            robot: [-gap, y, 0.0],
            v: 0.0,
            omega: 0.0,
            object: [s, 0.0, 0.0],
            object_twist: None,
        };
        let lost = |y, gap| m.contact_lost(&m.estimate(&obs(y, gap), None), 0.05);
        assert!(!lost(0.0, 0.0));
        assert!(!lost(0.25, 0.02));
        assert!(lost(0.0, 0.1), "separated behind the face");
        // On the face's line but beside the box: 0.5 and 1 m off centre.
        assert!(lost(0.5, 0.0));
        assert!(lost(-1.0, 0.0));
        assert!(
            !lost(0.3, 0.0),
            "at the face's end (0.2925 m) within tolerance"
        );
    }
}
