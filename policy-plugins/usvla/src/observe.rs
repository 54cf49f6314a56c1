//! An observation into network inputs, and a recorded action chunk into the normalised
//! training target: the one preprocessing path inference and training share.

use candle_core::{Device, Tensor};
use policy_api::Observation;

use crate::NetError;
use crate::config::{ActionFrame, NetConfig};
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

/// The measured contact force along the probe axis, N (positive pressing into the skin):
/// `-F · z`, with `F` the wrench's force in the base frame and `z` the probe axis, the TCP's
/// z axis, of the pose `x, y, z, roll, pitch, yaw`. The supervisor records
/// `observation.contact_force_n` the same way.
pub fn axial_force_n(pose: &[f64], wrench: &[f64; 6]) -> f64 {
    let rotation = policy_api::rotation::rpy_to_quaternion([pose[3], pose[4], pose[5]]);
    let axis = rotation * nalgebra::Vector3::z();
    -(wrench[0] * axis.x + wrench[1] * axis.y + wrench[2] * axis.z)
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
            stats: NormStats::from_json(norm_stats, config.state_width(), config.action_dim)?,
            tokenizer: PromptTokenizer::from_bytes(tokenizer, config.vocab_size)?,
            config: config.clone(),
            device: device.clone(),
        })
    }

    /// The network configuration.
    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// The normalisation statistics.
    pub fn stats(&self) -> &NormStats {
        &self.stats
    }

    /// Preprocesses an observation: the normalised state ([`Preprocessor::state`]) written
    /// into the prompt ([`Preprocessor::prompt`]) and the images ([`Preprocessor::images`]).
    pub fn prepare(&self, observation: &Observation) -> Result<NetInputs, NetError> {
        self.inputs(observation, &self.state(observation)?)
    }

    /// [`Preprocessor::prepare`] with the network state already taken from the observation.
    pub fn inputs(&self, observation: &Observation, state: &[f64]) -> Result<NetInputs, NetError> {
        let (tokens, token_valid) = self.prompt(&observation.prompt, state)?;
        let (images, image_valid, ultrasound) = self.images(observation)?;
        Ok(NetInputs {
            images,
            image_valid,
            tokens,
            token_valid,
            ultrasound,
        })
    }

    /// The state the network sees, [`NetConfig::state_width`] values: the first `state_dim`
    /// values of the observation's pose, then the axial force ([`axial_force_n`]) where the
    /// configuration asks for it.
    pub fn state(&self, observation: &Observation) -> Result<Vec<f64>, NetError> {
        let c = &self.config;
        if observation.state.len() < c.state_dim {
            return Err(NetError::Input(format!(
                "state has {} values, expected {}",
                observation.state.len(),
                c.state_dim
            )));
        }
        let mut state = observation.state[..c.state_dim].to_vec();
        if c.force_in_state {
            state.push(axial_force_n(&state, &observation.wrench));
        }
        Ok(state)
    }

    /// The prompt tokens for a task and a network state ([`Preprocessor::state`]; roll,
    /// pitch and yaw centred on the statistics, then quantile-normalised and written as
    /// 256-bin integers).
    pub fn prompt(&self, task: &str, state: &[f64]) -> Result<(Vec<u32>, Vec<bool>), NetError> {
        let width = self.config.state_width();
        if state.len() != width {
            return Err(NetError::Input(format!(
                "the network state has {} values, expected {width}",
                state.len()
            )));
        }
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(NetError::Input(format!("state[{i}] is not finite")));
        }
        let c = &self.config;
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

    /// An action row (`action_dim` values in the policy's convention) in the network's
    /// [`ActionFrame`], before normalisation, given the network state it answers.
    pub fn to_network_frame(&self, row: &[f64], state: &[f64]) -> Vec<f64> {
        match self.config.action_frame {
            ActionFrame::Absolute => row.to_vec(),
            ActionFrame::RelativeToState => row
                .iter()
                .zip(state)
                .enumerate()
                .map(|(d, (&a, &s))| {
                    if ANGLE_DIMS.contains(&d) {
                        wrap_near(a - s, 0.0)
                    } else {
                        a - s
                    }
                })
                .collect(),
        }
    }

    /// The inverse of [`Preprocessor::to_network_frame`]: an unnormalised network row back in
    /// the policy's convention (each angle the state's plus the difference, so the same
    /// rotation as the recorded row, unwrapped next to the state).
    pub fn from_network_frame(&self, row: &[f64], state: &[f64]) -> Vec<f64> {
        match self.config.action_frame {
            ActionFrame::Absolute => row.to_vec(),
            ActionFrame::RelativeToState => row.iter().zip(state).map(|(&a, &s)| s + a).collect(),
        }
    }

    /// A recorded chunk (up to `chunk_length` rows of `action_dim` values, in the action
    /// convention) answering the network state `state`, as the training target: each row in
    /// the network's action frame, quantile-normalised, zero-padded to `max_action_dim`, and
    /// rows past the recording's end zero and marked invalid.
    pub fn action_target(
        &self,
        rows: &[Vec<f64>],
        state: &[f64],
    ) -> Result<(Tensor, Vec<bool>), NetError> {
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
            let row = self.to_network_frame(row, state);
            for (d, v) in stats
                .normalize(&centre_angles(stats, &row))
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
    use crate::tokenize::tiny_tokenizer_json;
    use std::f64::consts::PI;

    fn small_preprocessor() -> Preprocessor {
        let c = NetConfig::small();
        let unit = NormStats::unit(c.state_width(), c.action_dim).to_json();
        Preprocessor::new(&c, &unit, tiny_tokenizer_json().as_bytes(), &Device::Cpu).unwrap()
    }

    #[test]
    fn axial_force_is_the_push_along_the_probe_axis() {
        // Roll pi: the probe axis (TCP z) points straight down, so a skin pushing back up
        // with 7 N is +7 N of contact; a sideways force adds nothing.
        let down = [0.4, 0.1, 0.2, PI, 0.0, 0.0];
        assert!((axial_force_n(&down, &[0.0, 0.0, 7.0, 0.0, 0.0, 0.0]) - 7.0).abs() < 1e-12);
        assert!(axial_force_n(&down, &[3.0, -2.0, 0.0, 0.5, 0.5, 0.5]).abs() < 1e-12);
        // Tilted 30 degrees about x from straight down: cos 30 of a vertical push.
        let tilted = [0.0, 0.0, 0.0, PI - PI / 6.0, 0.0, 0.0];
        let f = axial_force_n(&tilted, &[0.0, 0.0, 10.0, 0.0, 0.0, 0.0]);
        assert!((f - 10.0 * (PI / 6.0).cos()).abs() < 1e-12, "{f}");
    }

    #[test]
    fn the_small_network_sees_the_force_and_measures_actions_from_the_state() {
        let p = small_preprocessor();
        let observation = Observation {
            tick: 0,
            robot_time_s: 0.0,
            prompt: "scan".into(),
            state: vec![0.4, 0.1, 0.2, PI - 0.01, 0.02, -3.1],
            side_camera: None,
            wrist_camera: None,
            ultrasound: None,
            wrench: [0.0, 0.0, 6.0, 0.0, 0.0, 0.0],
        };
        let state = p.state(&observation).unwrap();
        assert_eq!(state.len(), 7);
        assert!((state[6] - 6.0 * (0.01f64).cos() * (0.02f64).cos()).abs() < 1e-9);
        // A row across the +-pi seam: its roll and yaw differences are small, not a turn.
        let row = [0.401, 0.1, 0.195, -PI + 0.01, 0.02, 3.1];
        let relative = p.to_network_frame(&row, &state);
        assert!((relative[0] - 0.001).abs() < 1e-12 && (relative[2] + 0.005).abs() < 1e-12);
        assert!((relative[3] - 0.02).abs() < 1e-12, "{}", relative[3]);
        assert!(
            (relative[5] - (6.2 - 2.0 * PI)).abs() < 1e-12,
            "{}",
            relative[5]
        );
        // Back to the same rotation, the angles within half a turn of the state's.
        let back = p.from_network_frame(&relative, &state);
        for d in 0..6 {
            let turns = (back[d] - row[d]) / (2.0 * PI);
            assert!(
                (turns - turns.round()).abs() < 1e-12,
                "{d}: {} vs {}",
                back[d],
                row[d]
            );
            assert!((back[d] - state[d]).abs() <= PI, "{d}");
        }
        // The prompt takes the network state, all seven values, and nothing else.
        assert!(p.prompt("scan", &state).is_ok());
        assert!(p.prompt("scan", &state[..6]).is_err());
    }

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
