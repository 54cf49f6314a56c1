//! An observation into network inputs, and a recorded action chunk into the normalised
//! training target: the one preprocessing path inference and training share.

use candle_core::{Device, Tensor};
use policy_api::Observation;

use crate::NetError;
use crate::config::NetConfig;
use crate::model::NetInputs;
use crate::norm::{NormStats, Stats};
use crate::preprocess::{Rgb, resize_with_pad, to_tensor, ultrasound};
use crate::tokenize::{PromptTokenizer, prompt_text};

/// The camera images, their validity and the ultrasound image, as network inputs.
pub type ImageInputs = (Vec<Tensor>, Vec<bool>, Option<Tensor>);

/// The roll, pitch and yaw components of a state or action row (the policy's convention is
/// an absolute TCP pose: position, then roll-pitch-yaw).
pub const ANGLE_DIMS: std::ops::Range<usize> = 3..6;

/// `a` wrapped to the turn centred on `centre`: `centre + wrap(a - centre)`, in
/// `[centre - pi, centre + pi)`.
pub fn wrap_near(a: f64, centre: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    centre + (a - centre + PI).rem_euclid(TAU) - PI
}

/// A row with each angle of [`ANGLE_DIMS`] moved by whole turns to lie within half a turn of
/// the middle of its quantile range. A probe pointing down has a roll near ±pi, where the
/// wrapped value jumps by a whole turn; centring keeps such angles continuous, so their
/// quantiles and normalised values mean something.
pub fn centre_angles(stats: &Stats, row: &[f64]) -> Vec<f64> {
    row.iter()
        .enumerate()
        .map(|(d, &v)| {
            if ANGLE_DIMS.contains(&d) && d < stats.q01.len() && d < stats.q99.len() {
                wrap_near(v, 0.5 * (stats.q01[d] + stats.q99[d]))
            } else {
                v
            }
        })
        .collect()
}

/// The configuration, statistics and tokenizer a checkpoint's inputs are prepared with.
pub struct Preprocessor {
    config: NetConfig,
    stats: NormStats,
    tokenizer: PromptTokenizer,
    device: Device,
}

impl Preprocessor {
    /// Parses `norm_stats.json` text and `tokenizer.json` bytes for `config`.
    pub fn new(
        config: &NetConfig,
        norm_stats: &str,
        tokenizer: &[u8],
        device: &Device,
    ) -> Result<Self, NetError> {
        Ok(Self {
            stats: NormStats::from_json(norm_stats, config.state_dim, config.action_dim)?,
            tokenizer: PromptTokenizer::from_bytes(tokenizer, config.vocab_size)?,
            config: config.clone(),
            device: device.clone(),
        })
    }

    /// The normalisation statistics.
    pub fn stats(&self) -> &NormStats {
        &self.stats
    }

    /// Preprocesses an observation: the normalised state written into the prompt
    /// ([`Preprocessor::prompt`]) and the images ([`Preprocessor::images`]).
    pub fn prepare(&self, observation: &Observation) -> Result<NetInputs, NetError> {
        let (tokens, token_valid) = self.prompt(&observation.prompt, &observation.state)?;
        let (images, image_valid, ultrasound) = self.images(observation)?;
        Ok(NetInputs {
            images,
            image_valid,
            tokens,
            token_valid,
            ultrasound,
        })
    }

    /// The prompt tokens for a task and a state (roll-pitch-yaw angles centred on the
    /// statistics, then quantile-normalised and written as 256-bin integers).
    pub fn prompt(&self, task: &str, state: &[f64]) -> Result<(Vec<u32>, Vec<bool>), NetError> {
        let c = &self.config;
        if state.len() < c.state_dim {
            return Err(NetError::Input(format!(
                "state has {} values, expected {}",
                state.len(),
                c.state_dim
            )));
        }
        let state = &state[..c.state_dim];
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(NetError::Input(format!("state[{i}] is not finite")));
        }
        let stats = self.stats.state()?;
        let normalized = stats.normalize(&centre_angles(stats, state));
        self.tokenizer
            .encode(&prompt_text(task, &normalized), c.max_token_len)
    }

    /// The camera images resized with padding (a missing camera is all -1 and marked invalid)
    /// and the ultrasound image cropped, contrast-equalised and resized.
    pub fn images(&self, observation: &Observation) -> Result<ImageInputs, NetError> {
        let c = &self.config;
        let device = &self.device;
        let side = c.vision.image_size;
        let cameras = [&observation.side_camera, &observation.wrist_camera];
        let mut images = Vec::with_capacity(c.num_cameras);
        let mut image_valid = Vec::with_capacity(c.num_cameras);
        for i in 0..c.num_cameras {
            match cameras.get(i).and_then(|c| c.as_ref()) {
                Some(image) => {
                    let rgb = resize_with_pad(&Rgb::from_image(image)?, side);
                    images.push(to_tensor(&rgb, device)?);
                    image_valid.push(true);
                }
                None => {
                    images.push(Tensor::full(-1f32, (3, side, side), device)?);
                    image_valid.push(false);
                }
            }
        }
        let ultrasound = match &observation.ultrasound {
            Some(image) => Some(to_tensor(
                &ultrasound(&Rgb::from_image(image)?, c.usfm.image_size),
                device,
            )?),
            None => None,
        };
        Ok((images, image_valid, ultrasound))
    }

    /// A recorded chunk (up to `chunk_length` rows of `action_dim` values, in the action
    /// convention) as the training target: each row quantile-normalised, zero-padded to
    /// `max_action_dim`, and rows past the recording's end zero and marked invalid.
    pub fn action_target(&self, rows: &[Vec<f64>]) -> Result<(Tensor, Vec<bool>), NetError> {
        let c = &self.config;
        if rows.is_empty() || rows.len() > c.chunk_length {
            return Err(NetError::Input(format!(
                "{} action rows, expected 1 to {}",
                rows.len(),
                c.chunk_length
            )));
        }
        let stats = self.stats.actions()?;
        let mut flat = vec![0f32; c.chunk_length * c.max_action_dim];
        for (step, row) in rows.iter().enumerate() {
            if row.len() != c.action_dim || row.iter().any(|v| !v.is_finite()) {
                return Err(NetError::Input(format!(
                    "action row {step} has {} values or a non-finite one, expected {} finite",
                    row.len(),
                    c.action_dim
                )));
            }
            for (d, v) in stats
                .normalize(&centre_angles(stats, row))
                .into_iter()
                .enumerate()
            {
                flat[step * c.max_action_dim + d] = v as f32;
            }
        }
        let valid = (0..c.chunk_length).map(|s| s < rows.len()).collect();
        let target = Tensor::from_vec(flat, (c.chunk_length, c.max_action_dim), &self.device)?;
        Ok((target, valid))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn angles_are_moved_by_whole_turns_to_within_half_a_turn_of_the_centre() {
        // A roll of -3.1 rad seen from a centre of 3.1 rad is 3.1 + (2 pi - 6.2) rad.
        assert!((wrap_near(-3.1, 3.1) - (2.0 * PI - 3.1)).abs() < 1e-12);
        assert!((wrap_near(0.5, 0.0) - 0.5).abs() < 1e-12);
        for &(a, c) in &[(10.0, 0.0), (-10.0, 3.0), (3.0, -3.0), (PI, PI)] {
            let w = wrap_near(a, c);
            let turns = (w - a) / (2.0 * PI);
            assert!((turns - turns.round()).abs() < 1e-9, "{a} -> {w}");
            assert!(w >= c - PI && w < c + PI, "{a} -> {w} about {c}");
        }
        let stats = Stats {
            mean: vec![],
            std: vec![],
            q01: vec![-1.0, -1.0, -1.0, 3.0, -0.1, -0.1],
            q99: vec![1.0, 1.0, 1.0, 3.3, 0.1, 0.1],
        };
        let row = [5.0, 0.0, 0.0, -3.1, 0.0, 0.0];
        let centred = centre_angles(&stats, &row);
        // Positions are never wrapped; the roll joins its neighbours near +pi.
        assert_eq!(centred[0], 5.0);
        assert!((centred[3] - (2.0 * PI - 3.1)).abs() < 1e-12);
    }
}
