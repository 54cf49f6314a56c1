//! Exact dataset statistics for `meta/stats.json`.
//!
//! Every feature gets `min, max, mean, std, count, q01, q10, q50, q90, q99`:
//! - vectors: per component, over all frames; every f32 value is kept (per
//!   component) so that quantiles are exact;
//! - images: per channel over all pixels of all frames, scaled to [0, 1]
//!   (value / 255), each stat shaped `(3, 1, 1)`; pixels are u8, so a 256-bin
//!   histogram per channel gives exact values;
//! - the standard columns: shape `[1]`, rebuilt from the episode list.
//!
//! `count` is `[number of frames]`. `std` is the population standard
//! deviation. All accumulation is in f64 (integer sums for histograms).
//!
//! Quantiles use numpy's default `method="linear"`: for the sorted values
//! `x[0..n]` and a quantile `q`, the virtual index is `h = (n - 1) * q`,
//! `lo = floor(h)`, `g = h - lo`, and the result interpolates between
//! `x[lo]` and `x[min(lo + 1, n - 1)]` with numpy's `_lerp`
//! (`a + (b - a) * g` for `g < 0.5`, `b - (b - a) * (1 - g)` otherwise).

use serde_json::{Value as Json, json};

use crate::{DatasetSpec, FeatureKind};

/// The quantiles written, with their key names.
pub(crate) const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// All stat keys lerobot's `get_feature_stats` produces.
pub(crate) const STAT_KEYS: [&str; 10] = [
    "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
];

/// Summary of one scalar series, as lerobot's `get_feature_stats` computes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// The 1, 10, 50, 90 and 99 % quantiles (numpy's linear interpolation).
    pub quantiles: [f64; 5],
}

impl Summary {
    /// The 1 % quantile.
    pub fn q01(&self) -> f64 {
        self.quantiles[0]
    }

    /// The median (the 50 % quantile).
    pub fn q50(&self) -> f64 {
        self.quantiles[2]
    }

    /// The 99 % quantile.
    pub fn q99(&self) -> f64 {
        self.quantiles[4]
    }
}

/// numpy's `_lerp(a, b, t)`.
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    let d = b - a;
    if t >= 0.5 {
        b - d * (1.0 - t)
    } else {
        a + d * t
    }
}

/// The linear-interpolation quantile of `n >= 1` sorted values given by `nth`.
fn quantile_by(n: u64, q: f64, nth: impl Fn(u64) -> f64) -> f64 {
    let last = n.saturating_sub(1);
    let h = last as f64 * q;
    let lo_f = h.floor();
    let lo = (lo_f as u64).min(last);
    let hi = (lo + 1).min(last);
    lerp(nth(lo), nth(hi), h - lo_f)
}

/// Summarises `values`, sorting them in place. `None` when empty.
pub fn summarize(values: &mut [f64]) -> Option<Summary> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
    let nth = |i: u64| values.get(i as usize).copied().unwrap_or(0.0);
    let mut quantiles = [0.0; 5];
    for (slot, (_, q)) in quantiles.iter_mut().zip(QUANTILES) {
        *slot = quantile_by(n as u64, q, nth);
    }
    Some(Summary {
        min: values[0],
        max: values[n - 1],
        mean,
        std: var.max(0.0).sqrt(),
        quantiles,
    })
}

/// Exact summary of u8 samples given as a 256-bin histogram, scaled by 1/255.
pub(crate) fn summarize_histogram(hist: &[u64; 256]) -> Option<Summary> {
    let n: u64 = hist.iter().sum();
    if n == 0 {
        return None;
    }
    let scale = |v: usize| v as f64 / 255.0;
    let min = hist.iter().position(|&c| c > 0).unwrap_or(0);
    let max = hist.iter().rposition(|&c| c > 0).unwrap_or(255);
    let sum: u128 = hist
        .iter()
        .enumerate()
        .map(|(v, &c)| u128::from(c) * v as u128)
        .sum();
    let mean = sum as f64 / n as f64 / 255.0;
    let var = hist
        .iter()
        .enumerate()
        .map(|(v, &c)| c as f64 * (scale(v) - mean) * (scale(v) - mean))
        .sum::<f64>()
        / n as f64;
    // Value of the k-th smallest sample (0-based).
    let nth = |k: u64| {
        let mut seen = 0u64;
        for (v, &c) in hist.iter().enumerate() {
            seen += c;
            if k < seen {
                return scale(v);
            }
        }
        scale(max)
    };
    let mut quantiles = [0.0; 5];
    for (slot, (_, q)) in quantiles.iter_mut().zip(QUANTILES) {
        *slot = quantile_by(n, q, nth);
    }
    Some(Summary {
        min: scale(min),
        max: scale(max),
        mean,
        std: var.max(0.0).sqrt(),
        quantiles,
    })
}

/// Per-feature accumulators; the open episode's contributions are kept
/// apart so that a discarded episode leaves no trace.
enum Acc {
    /// One series per component; `committed` values belong to ended episodes.
    Vector {
        dims: Vec<Vec<f32>>,
        committed: usize,
    },
    /// Per-channel histograms of ended episodes and of the open one.
    Image {
        committed: Box<[[u64; 256]; 3]>,
        pending: Box<[[u64; 256]; 3]>,
    },
}

/// Statistics of the caller's features, in spec order.
pub(crate) struct StatsAccumulator {
    features: Vec<Acc>,
}

impl StatsAccumulator {
    /// Empty accumulators for `spec`.
    pub(crate) fn new(spec: &DatasetSpec) -> Self {
        let features = spec
            .features
            .iter()
            .map(|f| match &f.kind {
                FeatureKind::Vector { names } => Acc::Vector {
                    dims: vec![Vec::new(); names.len()],
                    committed: 0,
                },
                FeatureKind::Image { .. } => Acc::Image {
                    committed: Box::new([[0; 256]; 3]),
                    pending: Box::new([[0; 256]; 3]),
                },
            })
            .collect();
        Self { features }
    }

    /// Adds a validated vector value of feature `i` to the open episode.
    pub(crate) fn add_vector(&mut self, i: usize, values: &[f32]) {
        if let Some(Acc::Vector { dims, .. }) = self.features.get_mut(i) {
            for (d, v) in dims.iter_mut().zip(values) {
                d.push(*v);
            }
        }
    }

    /// Adds a validated RGB8 image of feature `i` to the open episode.
    pub(crate) fn add_image(&mut self, i: usize, rgb: &[u8]) {
        if let Some(Acc::Image { pending, .. }) = self.features.get_mut(i) {
            for px in rgb.chunks_exact(3) {
                pending[0][px[0] as usize] += 1;
                pending[1][px[1] as usize] += 1;
                pending[2][px[2] as usize] += 1;
            }
        }
    }

    /// Makes the open episode's contributions permanent.
    pub(crate) fn commit(&mut self) {
        for acc in &mut self.features {
            match acc {
                Acc::Vector { dims, committed } => *committed = dims.first().map_or(0, Vec::len),
                Acc::Image { committed, pending } => {
                    for (c, p) in committed.iter_mut().zip(pending.iter_mut()) {
                        for (a, b) in c.iter_mut().zip(p.iter_mut()) {
                            *a += *b;
                            *b = 0;
                        }
                    }
                }
            }
        }
    }

    /// Forgets the open episode's contributions.
    pub(crate) fn discard(&mut self) {
        for acc in &mut self.features {
            match acc {
                Acc::Vector { dims, committed } => {
                    dims.iter_mut().for_each(|d| d.truncate(*committed))
                }
                Acc::Image { pending, .. } => **pending = [[0; 256]; 3],
            }
        }
    }

    /// The JSON stats of feature `i` (ended episodes only), `frames` being
    /// the dataset's frame count.
    pub(crate) fn feature_json(&self, i: usize, frames: u64) -> Json {
        match self.features.get(i) {
            Some(Acc::Vector { dims, committed }) => {
                let per_dim: Vec<Summary> = dims
                    .iter()
                    .filter_map(|d| {
                        let mut v: Vec<f64> = d[..(*committed).min(d.len())]
                            .iter()
                            .map(|&x| f64::from(x))
                            .collect();
                        summarize(&mut v)
                    })
                    .collect();
                vector_json(&per_dim, frames)
            }
            Some(Acc::Image { committed, .. }) => {
                let per_channel: Vec<Summary> =
                    committed.iter().filter_map(summarize_histogram).collect();
                image_json(&per_channel, frames)
            }
            None => Json::Null,
        }
    }
}

/// One stat per key from per-component summaries, each wrapped by `shape`.
fn stats_object(parts: &[Summary], frames: u64, shape: impl Fn(Vec<f64>) -> Json) -> Json {
    let pick = |f: &dyn Fn(&Summary) -> f64| shape(parts.iter().map(f).collect());
    let mut m = serde_json::Map::new();
    m.insert("min".into(), pick(&|s| s.min));
    m.insert("max".into(), pick(&|s| s.max));
    m.insert("mean".into(), pick(&|s| s.mean));
    m.insert("std".into(), pick(&|s| s.std));
    m.insert("count".into(), json!([frames]));
    for (k, (name, _)) in QUANTILES.iter().enumerate() {
        m.insert((*name).into(), pick(&|s| s.quantiles[k]));
    }
    Json::Object(m)
}

/// Stats of a vector (or shape `[1]`) feature: each key is a flat list.
pub(crate) fn vector_json(per_dim: &[Summary], frames: u64) -> Json {
    stats_object(per_dim, frames, |v| json!(v))
}

/// Stats of an image feature: each key is `[[[r]],[[g]],[[b]]]`.
pub(crate) fn image_json(per_channel: &[Summary], frames: u64) -> Json {
    stats_object(per_channel, frames, |v| {
        Json::Array(v.into_iter().map(|x| json!([[x]])).collect())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy_linear() {
        // np.quantile([1, 2, 3, 4], [.01, .1, .5, .9, .99]) = [1.03, 1.3, 2.5, 3.7, 3.97]
        let s = summarize(&mut [4.0, 1.0, 3.0, 2.0]).unwrap();
        for (got, want) in s.quantiles.iter().zip([1.03, 1.3, 2.5, 3.7, 3.97]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        assert_eq!((s.min, s.max, s.mean), (1.0, 4.0, 2.5));
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-12);
        let one = summarize(&mut [7.0]).unwrap();
        assert_eq!(
            (one.min, one.max, one.std, one.quantiles),
            (7.0, 7.0, 0.0, [7.0; 5])
        );
        assert!(summarize(&mut []).is_none());
    }

    #[test]
    fn histogram_summary_equals_summary_of_the_samples() {
        let mut hist = [0u64; 256];
        let mut samples = Vec::new();
        for (v, c) in [(0usize, 3u64), (17, 1), (128, 5), (255, 2)] {
            hist[v] = c;
            samples.extend(std::iter::repeat_n(v as f64 / 255.0, c as usize));
        }
        let a = summarize_histogram(&hist).unwrap();
        let b = summarize(&mut samples).unwrap();
        assert_eq!((a.min, a.max), (b.min, b.max));
        assert!((a.mean - b.mean).abs() < 1e-12 && (a.std - b.std).abs() < 1e-12);
        for (x, y) in a.quantiles.iter().zip(b.quantiles) {
            assert!((x - y).abs() < 1e-12, "{x} vs {y}");
        }
        assert!(summarize_histogram(&[0; 256]).is_none());
    }
}
