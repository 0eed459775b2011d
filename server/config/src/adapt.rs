//! Settings of online friction adaptation (issue 8): the controller fits
//! the floor friction μ_g of its model to the observed box motion over a
//! sliding window of control periods and plans the next solves with it.

use freepush_model::params::{check_range, ParamError};
use serde::{Deserialize, Serialize};

use crate::mpc::check_count;

/// Settings of the friction estimator (`adaptation` in a configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptationSettings {
    /// Fit μ_g online and plan with the estimate. Default false: on the
    /// physics plant with ±20 % mismatch every goal was reached either
    /// way and the boxes arrived slightly later with it (median time ratio
    /// 3.02 → 3.08 realistic), the estimate running to the lower clamp; on
    /// the model plant it changed nothing (docs/decisions/friction-adaptation.md).
    pub enabled: bool,
    /// Informative control periods kept in the sliding window. Default 100
    /// (10 s at δt = 0.1): pushing shows μ only in the box's transients, and
    /// with 2 mm / 0.5° of pose noise a shorter window pins it no better
    /// than the prior does. Range [2, 1000].
    pub window: usize,
    /// Informative periods the window must hold before the estimate moves
    /// off `object.mu`. Default 40. Range [1, window].
    pub min_samples: usize,
    /// Consecutive periods the model is rolled out over from one measured
    /// state before it restarts from the next: longer rollouts let the
    /// friction's effect on the box's motion grow above the pose noise
    /// (each segment's start is fitted too). Default 20 (2 s, about three
    /// of the model box's time constants at μ = 0.4, k = 3). Range [3, 100].
    pub segment: usize,
    /// A period says nothing about friction when the robot's forward
    /// speed or the box's speed is below this at either end, m/s.
    /// Default 0.03. Range [0, 5].
    pub min_speed: f64,
    /// The estimate stays in `[min_scale, max_scale] × object.mu`.
    /// Defaults 0.5 and 2. Ranges [0.05, 1] and [1, 20].
    pub min_scale: f64,
    pub max_scale: f64,
    /// Standard deviation of the measured contact coordinates (`d`, and
    /// `φ` as the arc `s φ`), m: how much one period's mismatch between
    /// model and observation is worth. Default 0.005, what 2 mm / 0.5° of
    /// pose noise gives. Range [1e-5, 1].
    pub noise_m: f64,
    /// Spread of the prior on μ_g, as a fraction of `object.mu`: the
    /// estimate leaves `object.mu` only as far as the window's evidence
    /// outweighs it. Default 0.25 (the bench draws μ within ±20 %).
    /// Range [0.01, 10].
    pub prior_fraction: f64,
}

impl Default for AdaptationSettings {
    fn default() -> Self {
        Self {
            enabled: false,
            window: 100,
            min_samples: 40,
            segment: 20,
            min_speed: 0.03,
            min_scale: 0.5,
            max_scale: 2.0,
            noise_m: 0.005,
            prior_fraction: 0.25,
        }
    }
}

impl AdaptationSettings {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_count("adaptation.window", self.window, 2, 1000)?;
        check_count("adaptation.min_samples", self.min_samples, 1, self.window)?;
        check_count("adaptation.segment", self.segment, 3, 100)?;
        check_range("adaptation.min_speed", self.min_speed, 0.0, 5.0)?;
        check_range("adaptation.min_scale", self.min_scale, 0.05, 1.0)?;
        check_range("adaptation.max_scale", self.max_scale, 1.0, 20.0)?;
        check_range("adaptation.noise_m", self.noise_m, 1e-5, 1.0)?;
        check_range("adaptation.prior_fraction", self.prior_fraction, 0.01, 10.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        AdaptationSettings::default().validate().unwrap();
    }

    #[test]
    fn out_of_range_values_name_their_field() {
        let d = AdaptationSettings::default();
        let cases = [
            (AdaptationSettings { window: 1, ..d }, "adaptation.window"),
            (
                AdaptationSettings {
                    min_samples: 0,
                    ..d
                },
                "adaptation.min_samples",
            ),
            (
                AdaptationSettings {
                    min_samples: d.window + 1,
                    ..d
                },
                "adaptation.min_samples",
            ),
            (AdaptationSettings { segment: 2, ..d }, "adaptation.segment"),
            (
                AdaptationSettings {
                    min_speed: f64::NAN,
                    ..d
                },
                "adaptation.min_speed",
            ),
            (
                AdaptationSettings {
                    min_scale: 1.5,
                    ..d
                },
                "adaptation.min_scale",
            ),
            (
                AdaptationSettings {
                    max_scale: 0.9,
                    ..d
                },
                "adaptation.max_scale",
            ),
            (
                AdaptationSettings { noise_m: 0.0, ..d },
                "adaptation.noise_m",
            ),
            (
                AdaptationSettings {
                    prior_fraction: 11.0,
                    ..d
                },
                "adaptation.prior_fraction",
            ),
        ];
        for (s, field) in cases {
            assert_eq!(s.validate().unwrap_err().field, field, "{s:?}");
        }
    }
}
