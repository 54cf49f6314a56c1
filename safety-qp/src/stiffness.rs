//! Online contact-stiffness estimate: recursive least squares on force versus indentation,
//! clamped to configured bounds, giving the interval `[k_lo, k_hi]` the force constraint uses.
//!
//! Model: `F = k δ + c` (δ the indentation along the normal, c absorbs the sensor bias and the
//! unknown contact onset). With forgetting factor λ, each sample `(δ, F)` updates
//! `θ = [k, c]` and its covariance `P` by the standard RLS recursion. Until the samples span
//! enough indentation the estimate is not trusted and the configured bounds are returned.

use crate::state::StiffnessBounds;
use nalgebra::{Matrix2, Vector2};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A sample the estimator refused.
#[derive(Debug, Error, Clone, PartialEq)]
#[error("stiffness sample refused: {0}")]
pub struct StiffnessError(pub String);

/// Estimator configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct StiffnessConfig {
    /// Lowest stiffness ever reported, N/m.
    pub min_n_m: f64,
    /// Highest stiffness ever reported, N/m.
    pub max_n_m: f64,
    /// RLS forgetting factor in (0, 1].
    pub forgetting: f64,
    /// Indentation span the samples must cover before the estimate is trusted, m.
    pub min_span_m: f64,
    /// Half-width of the reported interval in standard errors.
    pub confidence_sigmas: f64,
    /// Smallest relative half-width of the reported interval (model error allowance).
    pub min_relative_width: f64,
}

impl Default for StiffnessConfig {
    fn default() -> Self {
        Self {
            min_n_m: 200.0,
            max_n_m: 2000.0,
            forgetting: 0.995,
            min_span_m: 0.002,
            confidence_sigmas: 3.0,
            min_relative_width: 0.25,
        }
    }
}

/// Recursive least-squares stiffness estimator.
#[derive(Clone, Debug)]
pub struct StiffnessEstimator {
    config: StiffnessConfig,
    theta: Vector2<f64>,
    covariance: Matrix2<f64>,
    residual_variance: f64,
    lowest: f64,
    highest: f64,
    samples: u64,
}

impl StiffnessEstimator {
    /// A fresh estimator (returns the configured bounds until it has seen enough).
    pub fn new(config: StiffnessConfig) -> Result<Self, StiffnessError> {
        let c = &config;
        let ok = c.min_n_m.is_finite()
            && c.max_n_m.is_finite()
            && c.min_n_m > 0.0
            && c.min_n_m <= c.max_n_m
            && c.forgetting > 0.0
            && c.forgetting <= 1.0
            && c.min_span_m > 0.0
            && c.confidence_sigmas > 0.0
            && c.min_relative_width >= 0.0;
        if !ok {
            return Err(StiffnessError("invalid estimator configuration".into()));
        }
        let mid = 0.5 * (c.min_n_m + c.max_n_m);
        Ok(Self {
            theta: Vector2::new(mid, 0.0),
            covariance: Matrix2::new(1.0e4, 0.0, 0.0, 1.0e2),
            residual_variance: 1.0,
            lowest: f64::INFINITY,
            highest: f64::NEG_INFINITY,
            samples: 0,
            config,
        })
    }

    /// Adds one sample: indentation along the normal (m) and measured normal force (N).
    pub fn update(&mut self, indentation_m: f64, force_n: f64) -> Result<(), StiffnessError> {
        if !(indentation_m.is_finite() && force_n.is_finite()) {
            return Err(StiffnessError("non-finite indentation or force".into()));
        }
        if indentation_m.abs() > 1.0 || force_n.abs() > 1.0e4 {
            return Err(StiffnessError(
                "indentation or force out of physical range".into(),
            ));
        }
        let lambda = self.config.forgetting;
        // Regressor scaled to mm so both parameters are of order one.
        let phi = Vector2::new(indentation_m * 1000.0, 1.0);
        let p_phi = self.covariance * phi;
        let denominator = lambda + phi.dot(&p_phi);
        let gain = p_phi / denominator;
        let predicted = phi.dot(&Vector2::new(self.theta[0] / 1000.0, self.theta[1]));
        let residual = force_n - predicted;
        let step = gain * residual;
        self.theta += Vector2::new(step[0] * 1000.0, step[1]);
        self.covariance = (self.covariance - gain * p_phi.transpose()) / lambda;
        self.residual_variance =
            lambda * self.residual_variance + (1.0 - lambda) * residual * residual;
        self.lowest = self.lowest.min(indentation_m);
        self.highest = self.highest.max(indentation_m);
        self.samples += 1;
        Ok(())
    }

    /// Point estimate of the stiffness, N/m, once trusted.
    pub fn estimate_n_m(&self) -> Option<f64> {
        self.trusted().then_some(self.theta[0])
    }

    fn trusted(&self) -> bool {
        self.samples >= 10
            && self.highest - self.lowest >= self.config.min_span_m
            && self.theta[0].is_finite()
    }

    /// The interval handed to the force constraint, always inside the configured bounds.
    pub fn bounds(&self) -> StiffnessBounds {
        let c = &self.config;
        if !self.trusted() {
            return StiffnessBounds {
                lower_n_m: c.min_n_m,
                upper_n_m: c.max_n_m,
            };
        }
        let k = self.theta[0];
        // Standard error of k in N/m: sqrt(P_kk σ²) in N/mm, times 1000.
        let sigma = (self.covariance[(0, 0)].max(0.0) * self.residual_variance).sqrt() * 1000.0;
        let half_width = (c.confidence_sigmas * sigma).max(c.min_relative_width * k.abs());
        let lower = (k - half_width).clamp(c.min_n_m, c.max_n_m);
        let upper = (k + half_width).clamp(c.min_n_m, c.max_n_m);
        StiffnessBounds {
            lower_n_m: lower.min(upper),
            upper_n_m: upper.max(lower),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_to_the_true_stiffness_and_brackets_it() {
        let mut estimator = StiffnessEstimator::new(StiffnessConfig::default()).unwrap();
        assert_eq!(
            estimator.bounds(),
            StiffnessBounds {
                lower_n_m: 200.0,
                upper_n_m: 2000.0
            }
        );
        let true_k = 800.0;
        for i in 0..200 {
            let depth = 0.0005 * (i % 20) as f64;
            let noise = 0.05 * ((i * 7919) % 13) as f64 / 13.0 - 0.025;
            estimator
                .update(depth, true_k * depth + 0.3 + noise)
                .unwrap();
        }
        let k = estimator.estimate_n_m().unwrap();
        assert!((k - true_k).abs() < 20.0, "{k}");
        let b = estimator.bounds();
        assert!(b.lower_n_m <= true_k && true_k <= b.upper_n_m, "{b:?}");
        assert!(b.upper_n_m - b.lower_n_m < 1000.0);
    }

    #[test]
    fn stays_inside_configured_bounds_for_implausible_data() {
        let mut estimator = StiffnessEstimator::new(StiffnessConfig::default()).unwrap();
        for i in 0..100 {
            let depth = 0.0002 * i as f64;
            estimator.update(depth, 50_000.0 * depth).unwrap();
        }
        let b = estimator.bounds();
        assert_eq!(b.upper_n_m, 2000.0);
        assert!(b.lower_n_m >= 200.0);
    }

    #[test]
    fn refuses_bad_samples_and_configs_and_is_untrusted_without_span() {
        let mut estimator = StiffnessEstimator::new(StiffnessConfig::default()).unwrap();
        assert!(estimator.update(f64::NAN, 1.0).is_err());
        assert!(estimator.update(0.001, f64::INFINITY).is_err());
        for _ in 0..50 {
            estimator.update(0.003, 2.4).unwrap();
        }
        assert_eq!(estimator.estimate_n_m(), None);
        let bad = StiffnessConfig {
            min_n_m: 3000.0,
            ..StiffnessConfig::default()
        };
        assert!(StiffnessEstimator::new(bad).is_err());
    }
}
