//! What a real robot stack measures, around any [`Plant`]: Gaussian noise
//! on the robot's and the object's poses, no object twist (the server then
//! differentiates poses), and actuation delay.
//!
//! [`Sensed::observe`] is repeatable between steps: the noise of an
//! observation is drawn once, when the plant is wrapped and after each
//! [`Plant::step`], and the noisy observation is cached. The robot's own
//! `(v, ω)` (odometry) and, when kept, the object twist pass through
//! unchanged. [`Plant::truth`] and [`Plant::object_pose`] stay the truth,
//! for scoring.

use std::collections::VecDeque;

use freepush_model::params::check_range;
use freepush_model::{Observation, ParamError};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::Plant;

/// Most periods of actuation delay [`SensingSettings::validate`] accepts.
pub const MAX_DELAY_PERIODS: u32 = 5;

/// Settings of the sensing wrapper (`plant.sensing` in a configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensingSettings {
    /// Standard deviation of the noise on each position coordinate of both
    /// poses, m (independent per coordinate, per pose, per observation).
    /// Default 0 (exact). Range [0, 1].
    pub position_sigma_m: f64,
    /// Standard deviation of the noise on both headings, degrees. Default 0
    /// (exact). Range [0, 45].
    pub angle_sigma_deg: f64,
    /// Observations carry the object's twist. Default true; false sets
    /// `object_twist` to `None`, so the server derives rates from poses.
    pub twist: bool,
    /// Actuation delay in control periods: the command applied during a
    /// period is the one received `delay_periods` periods earlier. Until
    /// the first command comes through, the robot's velocity loop holds
    /// the velocity the robot had when the plant was wrapped (zero from
    /// rest). Default 0. Range [0, 5].
    pub delay_periods: u32,
    /// Seed of the noise generator (a fixed seed gives the same noise on the
    /// same platform). Default 1.
    pub seed: u64,
}

impl Default for SensingSettings {
    fn default() -> Self {
        Self {
            position_sigma_m: 0.0,
            angle_sigma_deg: 0.0,
            twist: true,
            delay_periods: 0,
            seed: 1,
        }
    }
}

impl SensingSettings {
    /// What a motion-capture or well-tuned localisation stack gives: 2 mm
    /// and 0.5° of noise on each pose, no twist (rates from poses), one
    /// period of actuation delay. The default seed.
    pub fn realistic() -> Self {
        Self {
            position_sigma_m: 0.002,
            angle_sigma_deg: 0.5,
            twist: false,
            delay_periods: 1,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        check_range(
            "plant.sensing.position_sigma_m",
            self.position_sigma_m,
            0.0,
            1.0,
        )?;
        check_range(
            "plant.sensing.angle_sigma_deg",
            self.angle_sigma_deg,
            0.0,
            45.0,
        )?;
        check_range(
            "plant.sensing.delay_periods",
            f64::from(self.delay_periods),
            0.0,
            f64::from(MAX_DELAY_PERIODS),
        )
    }
}

/// A plant seen through [`SensingSettings`]: noisy poses, optional twist,
/// delayed commands.
#[derive(Debug, Clone)]
pub struct Sensed<P: Plant> {
    inner: P,
    settings: SensingSettings,
    rng: SmallRng,
    /// Commands received but not yet applied, oldest first; always
    /// `delay_periods` long between steps.
    pending: VecDeque<(f64, f64)>,
    observation: Observation,
}

impl<P: Plant> Sensed<P> {
    /// Wraps `inner`; its current observation gets the first noise draw.
    pub fn new(inner: P, settings: &SensingSettings) -> Result<Self, ParamError> {
        settings.validate()?;
        let truth = inner.observe();
        let pending =
            std::iter::repeat_n((truth.v, truth.omega), settings.delay_periods as usize).collect();
        let mut sensed = Self {
            inner,
            settings: *settings,
            rng: SmallRng::seed_from_u64(settings.seed),
            pending,
            observation: truth,
        };
        sensed.observation = sensed.measure();
        Ok(sensed)
    }

    /// The wrapped plant.
    pub fn inner(&self) -> &P {
        &self.inner
    }

    /// The wrapped plant, mutably (changing it does not refresh the cached
    /// observation until the next step).
    pub fn inner_mut(&mut self) -> &mut P {
        &mut self.inner
    }

    pub fn into_inner(self) -> P {
        self.inner
    }

    pub fn settings(&self) -> &SensingSettings {
        &self.settings
    }

    /// A fresh noisy observation of the inner plant.
    fn measure(&mut self) -> Observation {
        let mut o = self.inner.observe();
        let sp = self.settings.position_sigma_m;
        let sa = self.settings.angle_sigma_deg.to_radians();
        // Always draw all six numbers, so that the noise sequence of a seed
        // does not depend on the sigmas.
        for pose in [&mut o.robot, &mut o.object] {
            let n: [f64; 3] = std::array::from_fn(|_| self.rng.sample(StandardNormal));
            pose[0] += sp * n[0];
            pose[1] += sp * n[1];
            pose[2] += sa * n[2];
        }
        if !self.settings.twist {
            o.object_twist = None;
        }
        o
    }
}

impl<P: Plant> Plant for Sensed<P> {
    fn step(&mut self, v: f64, omega: f64) {
        self.pending.push_back((v, omega));
        let (v, omega) = self
            .pending
            .pop_front()
            .expect("the queue holds the command just received");
        self.inner.step(v, omega);
        self.observation = self.measure();
    }

    fn observe(&self) -> Observation {
        self.observation
    }

    /// The inner plant's truth, free of this wrapper's noise.
    fn truth(&self) -> Observation {
        self.inner.truth()
    }

    fn time(&self) -> f64 {
        self.inner.time()
    }

    fn dt(&self) -> f64 {
        self.inner.dt()
    }

    /// The true pose, for scoring.
    fn object_pose(&self) -> [f64; 3] {
        self.inner.object_pose()
    }
}
