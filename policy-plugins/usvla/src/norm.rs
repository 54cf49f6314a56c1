//! Quantile normalisation from `norm_stats.json` (openpi layout) and the 256-bin state
//! discretisation written into the prompt.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::NetError;

/// Statistics of one quantity (state or actions).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Means (kept for completeness; quantile normalisation does not use them).
    #[serde(default)]
    pub mean: Vec<f64>,
    /// Standard deviations (likewise unused here).
    #[serde(default)]
    pub std: Vec<f64>,
    /// 1 % quantiles, mapped to -1.
    pub q01: Vec<f64>,
    /// 99 % quantiles, mapped to +1.
    pub q99: Vec<f64>,
}

/// `norm_stats.json`: `{"norm_stats": {"state": Stats, "actions": Stats}}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    /// Statistics by key; `state` and `actions` are required.
    pub norm_stats: BTreeMap<String, Stats>,
}

const EPS: f64 = 1e-6;

impl Stats {
    fn check(&self, key: &str, dim: usize) -> Result<(), NetError> {
        let bad = |why: String| Err(NetError::NormStats(format!("{key}: {why}")));
        if self.q01.len() < dim || self.q99.len() < dim {
            return bad(format!(
                "q01 has {} and q99 {} values, need at least {dim}",
                self.q01.len(),
                self.q99.len()
            ));
        }
        for (i, (lo, hi)) in self.q01.iter().zip(&self.q99).enumerate() {
            if !lo.is_finite() || !hi.is_finite() || hi < lo || (hi - lo).abs() > 1e12 {
                return bad(format!(
                    "q01[{i}] = {lo}, q99[{i}] = {hi} is not a finite range"
                ));
            }
        }
        Ok(())
    }

    /// `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1`.
    pub fn normalize(&self, x: &[f64]) -> Vec<f64> {
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - self.q01[i]) / (self.q99[i] - self.q01[i] + EPS) * 2.0 - 1.0)
            .collect()
    }

    /// The inverse: `(y + 1) / 2 * (q99 - q01 + 1e-6) + q01`.
    pub fn unnormalize(&self, y: &[f64]) -> Vec<f64> {
        y.iter()
            .enumerate()
            .map(|(i, v)| (v + 1.0) / 2.0 * (self.q99[i] - self.q01[i] + EPS) + self.q01[i])
            .collect()
    }
}

impl NormStats {
    /// Parses `norm_stats.json`, requiring `state` with `state_dim` and `actions` with
    /// `action_dim` finite quantile ranges.
    pub fn from_json(text: &str, state_dim: usize, action_dim: usize) -> Result<Self, NetError> {
        let stats: Self = serde_json::from_str(text)
            .map_err(|e| NetError::NormStats(format!("norm_stats.json: {e}")))?;
        stats.state()?.check("state", state_dim)?;
        stats.actions()?.check("actions", action_dim)?;
        Ok(stats)
    }

    fn get(&self, key: &str) -> Result<&Stats, NetError> {
        self.norm_stats
            .get(key)
            .ok_or_else(|| NetError::NormStats(format!("norm_stats.json has no {key:?} entry")))
    }

    /// State statistics.
    pub fn state(&self) -> Result<&Stats, NetError> {
        self.get("state")
    }

    /// Action statistics.
    pub fn actions(&self) -> Result<&Stats, NetError> {
        self.get("actions")
    }

    /// Identity-like statistics (q01 = -1, q99 = 1) for random checkpoints.
    pub fn unit(state_dim: usize, action_dim: usize) -> Self {
        let s = |n: usize| Stats {
            mean: vec![0.0; n],
            std: vec![1.0; n],
            q01: vec![-1.0; n],
            q99: vec![1.0; n],
        };
        Self {
            norm_stats: [
                ("state".into(), s(state_dim)),
                ("actions".into(), s(action_dim)),
            ]
            .into_iter()
            .collect(),
        }
    }

    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// 256-bin discretisation of a normalised value: `digitize(x, linspace(-1, 1, 257)[:-1]) - 1`,
/// clamped to 0..=255 (values below -1 would give -1 there).
pub fn discretize(x: f64) -> u8 {
    if !x.is_finite() {
        return if x > 0.0 { 255 } else { 0 };
    }
    // Bin edges e_k = -1 + 2k/256; digitize counts edges <= x.
    let count = (0..256)
        .filter(|&k| -1.0 + 2.0 * k as f64 / 256.0 <= x)
        .count() as i64;
    (count - 1).clamp(0, 255) as u8
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn quantiles_map_to_unit_range_and_back() {
        let s = Stats {
            mean: vec![],
            std: vec![],
            q01: vec![0.0, -2.0],
            q99: vec![1.0, 2.0],
        };
        let n = s.normalize(&[0.0, 2.0]);
        assert!((n[0] + 1.0).abs() < 1e-5 && (n[1] - 1.0).abs() < 1e-5);
        let back = s.unnormalize(&n);
        assert!((back[0]).abs() < 1e-12 && (back[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn discretisation_matches_numpy_digitize() {
        assert_eq!(discretize(-1.0), 0);
        assert_eq!(discretize(-0.999), 0);
        assert_eq!(discretize(0.0), 128);
        assert_eq!(discretize(-1e-9), 127);
        assert_eq!(discretize(0.999), 255);
        assert_eq!(discretize(5.0), 255);
        assert_eq!(discretize(-5.0), 0);
        assert_eq!(discretize(f64::NAN), 0);
    }

    #[test]
    fn missing_or_bad_entries_are_refused() {
        let good = NormStats::unit(6, 6);
        assert!(NormStats::from_json(&good.to_json(), 6, 6).is_ok());
        assert!(NormStats::from_json(&good.to_json(), 7, 6).is_err());
        let mut bad = good.clone();
        bad.norm_stats.remove("actions");
        assert!(NormStats::from_json(&bad.to_json(), 6, 6).is_err());
        let mut bad = good;
        bad.norm_stats.get_mut("state").unwrap().q01[0] = 3.0;
        assert!(NormStats::from_json(&bad.to_json(), 6, 6).is_err());
    }

    proptest! {
        #[test]
        fn norm_stats_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            let _ = NormStats::from_json(&String::from_utf8_lossy(&bytes), 6, 6);
        }

        #[test]
        fn mutated_norm_stats_never_panic(pos in 0usize..4000, byte in any::<u8>()) {
            let mut text = NormStats::unit(6, 6).to_json().into_bytes();
            let i = pos % text.len();
            text[i] = byte;
            let _ = NormStats::from_json(&String::from_utf8_lossy(&text), 6, 6);
        }
    }
}
