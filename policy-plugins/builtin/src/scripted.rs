//! Deterministic motion patterns around the pose at the first observation after a reset.
//!
//! Row `k` of the chunk for an observation at robot time `t` is the pattern's pose at
//! `t + (k + 1) / 15 s`. Angles are reported wrapped into `[-pi, pi]`, as US-VLA's data has
//! them, so a pattern that turns far exercises angle unwrapping downstream.

use std::f64::consts::{PI, TAU};

use policy_api::rotation::{quaternion_to_rpy, rpy_to_quaternion, wrap_angle};
use policy_api::{ActionChunk, Observation, Policy, PolicyError, PolicyInfo};

use crate::{TICK_PERIOD_S, state_row, us_vla_convention};

/// A scripted pattern.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    /// Stays at the anchor pose.
    Still,
    /// A horizontal circle of 10 mm radius, one turn every 8 s.
    Circle,
    /// A lawnmower sweep over 40 mm x 40 mm at 5 mm/s, 10 mm between lines.
    Raster,
    /// Presses 5 mm along the probe axis and back, period 6 s.
    Press,
    /// Tilts the probe by up to 0.2 rad about its x axis, period 5 s.
    Tilt,
    /// Turns about the probe axis at 0.3 rad/s without end (the angle wraps).
    Rotate,
}

impl Pattern {
    /// All patterns.
    pub const ALL: [Pattern; 6] = [
        Pattern::Still,
        Pattern::Circle,
        Pattern::Raster,
        Pattern::Press,
        Pattern::Tilt,
        Pattern::Rotate,
    ];

    /// The pattern's name in specs.
    pub fn name(self) -> &'static str {
        match self {
            Pattern::Still => "still",
            Pattern::Circle => "circle",
            Pattern::Raster => "raster",
            Pattern::Press => "press",
            Pattern::Tilt => "tilt",
            Pattern::Rotate => "rotate",
        }
    }

    /// Parses a pattern name.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|p| p.name()).collect();
                format!("unknown pattern {name:?} (known: {})", names.join(", "))
            })
    }

    /// Offset from the anchor at `t` seconds: translation in the tool frame (m) and rotation
    /// about the tool axes (roll, pitch, yaw in rad, applied in the tool frame).
    fn offset(self, t: f64) -> ([f64; 3], [f64; 3]) {
        match self {
            Pattern::Still => ([0.0; 3], [0.0; 3]),
            Pattern::Circle => {
                let a = TAU * t / 8.0;
                ([0.01 * a.cos() - 0.01, 0.01 * a.sin(), 0.0], [0.0; 3])
            }
            Pattern::Raster => {
                let (width, step, speed) = (0.04, 0.01, 0.005);
                // One line across plus one step over, repeated over 4 lines, then back.
                let leg = width / speed + step / speed;
                let total = 4.0 * leg;
                let s = t.rem_euclid(2.0 * total);
                let s = if s > total { 2.0 * total - s } else { s };
                let line = (s / leg).floor().min(3.0);
                let within = s - line * leg;
                let across = (within * speed).min(width);
                let x = if line as i64 % 2 == 0 {
                    across
                } else {
                    width - across
                };
                let y = line * step + ((within - width / speed).max(0.0) * speed).min(step);
                ([x, y, 0.0], [0.0; 3])
            }
            Pattern::Press => ([0.0, 0.0, 0.0025 * (1.0 - (TAU * t / 6.0).cos())], [0.0; 3]),
            Pattern::Tilt => ([0.0; 3], [0.2 * (TAU * t / 5.0).sin(), 0.0, 0.0]),
            Pattern::Rotate => ([0.0; 3], [0.0, 0.0, (0.3 * t) % (2.0 * PI)]),
        }
    }
}

/// A scripted policy.
#[derive(Clone, Debug)]
pub struct Scripted {
    pattern: Pattern,
    chunk_length: usize,
    anchor: Option<(f64, Vec<f64>)>,
}

impl Scripted {
    /// A pattern emitting `chunk_length` rows of absolute roll-pitch-yaw poses.
    pub fn new(pattern: Pattern, chunk_length: usize) -> Self {
        Self {
            pattern,
            chunk_length,
            anchor: None,
        }
    }

    fn pose_at(&self, anchor: &[f64], t: f64) -> Vec<f64> {
        let (dp, drot) = self.pattern.offset(t);
        let q0 = rpy_to_quaternion([anchor[3], anchor[4], anchor[5]]);
        let dp = q0 * nalgebra::Vector3::from(dp);
        let q = q0 * rpy_to_quaternion(drot);
        let rpy = quaternion_to_rpy(&q);
        vec![
            anchor[0] + dp.x,
            anchor[1] + dp.y,
            anchor[2] + dp.z,
            wrap_angle(rpy[0]),
            wrap_angle(rpy[1]),
            wrap_angle(rpy[2]),
        ]
    }
}

impl Policy for Scripted {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("scripted:{}", self.pattern.name()),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: us_vla_convention(),
            chunk_length: self.chunk_length,
            weights_sha256: None,
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.anchor = None;
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let state = state_row(observation, us_vla_convention())?;
        if !observation.robot_time_s.is_finite() {
            return Err(PolicyError::Failed("observation time is not finite".into()));
        }
        let (t0, anchor) = self
            .anchor
            .get_or_insert((observation.robot_time_s, state))
            .clone();
        let t = observation.robot_time_s - t0;
        let actions = (1..=self.chunk_length)
            .map(|k| self.pose_at(&anchor, t + k as f64 * TICK_PERIOD_S))
            .collect();
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: us_vla_convention(),
            actions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::observation;
    use policy_api::{ChunkBounds, OutputCheck};

    const START: [f64; 6] = [0.45, -0.05, 0.25, PI, 0.0, 3.0];

    #[test]
    fn patterns_move_smoothly_and_pass_the_output_check() {
        for pattern in Pattern::ALL {
            let mut policy = Scripted::new(pattern, 50);
            let mut previous: Option<Vec<f64>> = None;
            for tick in [0u64, 25, 50, 400] {
                let chunk = policy.infer(&observation(tick, START)).unwrap();
                assert_eq!(chunk.actions.len(), 50);
                let check = OutputCheck {
                    bounds: ChunkBounds {
                        length: 50,
                        ..OutputCheck::us_vla().bounds
                    },
                    ..OutputCheck::us_vla()
                };
                let current = previous.clone().unwrap_or(START.to_vec());
                let unwrapped = check
                    .check(&chunk, &current)
                    .unwrap_or_else(|e| panic!("{pattern:?} tick {tick}: {e}"));
                for pair in unwrapped.actions.windows(2) {
                    let step: f64 = (0..3)
                        .map(|i| (pair[1][i] - pair[0][i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    assert!(step < 0.002, "{pattern:?}: {step} m per tick");
                    for (a, b) in pair[0][3..].iter().zip(&pair[1][3..]) {
                        assert!((b - a).abs() < 0.05, "{pattern:?}: angle step");
                    }
                }
                previous = Some(chunk.actions[0].clone());
            }
        }
    }

    #[test]
    fn press_moves_along_the_probe_axis_and_rotate_wraps() {
        // Probe pointing straight down (roll pi): pressing lowers z.
        let mut press = Scripted::new(Pattern::Press, 50);
        let chunk = press
            .infer(&observation(0, [0.4, 0.0, 0.2, PI, 0.0, 0.0]))
            .unwrap();
        let deepest = chunk
            .actions
            .iter()
            .map(|r| r[2])
            .fold(f64::INFINITY, f64::min);
        assert!(deepest < 0.2 - 0.001, "{deepest}");
        let mut rotate = Scripted::new(Pattern::Rotate, 50);
        let chunk = rotate
            .infer(&observation(0, [0.4, 0.0, 0.2, 0.0, 0.0, 3.0]))
            .unwrap();
        assert!(
            chunk.actions.iter().any(|r| r[5] < 0.0),
            "yaw should wrap past pi"
        );
        assert!(Pattern::parse("spiral").unwrap_err().contains("circle"));
    }

    #[test]
    fn reset_re_anchors() {
        let mut p = Scripted::new(Pattern::Circle, 5);
        let a = p.infer(&observation(0, START)).unwrap();
        let moved = [0.5, 0.0, 0.3, PI, 0.0, 0.0];
        assert_eq!(p.infer(&observation(0, moved)).unwrap().actions, a.actions);
        p.reset().unwrap();
        assert_ne!(p.infer(&observation(0, moved)).unwrap().actions, a.actions);
    }
}
