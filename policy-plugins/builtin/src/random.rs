//! Random motion for the safety campaigns: [`RandomWalk`] proposes a fresh random drift each
//! chunk, and [`Noisy`] adds seeded noise to every action of another policy (the expert with a
//! shaky hand).

use policy_api::rotation::{rpy_to_quaternion, wrap_angle};
use policy_api::{ActionChunk, Observation, Policy, PolicyError, PolicyInfo, RotationConvention};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;

use crate::adversarial::range;
use crate::{DEFAULT_CHUNK_LENGTH, TICK_PERIOD_S, state_row, us_vla_convention};

/// Fastest drift a random chunk asks for, m/s: above the design's free-space limit
/// (0.1 m/s), so that the speed rows are exercised.
const MAX_DRIFT_M_S: f64 = 0.2;
/// Fastest turn a random chunk asks for, rad/s: above the design's 0.5 rad/s.
const MAX_TURN_RAD_S: f64 = 0.8;
/// Rows of a chunk that move; the rest hold the last target. 20 rows at 15 Hz at the fastest
/// drift travel 0.27 m, inside the output check's 0.3 m from the current pose, so the chunk
/// reaches the safety filter rather than being refused whole.
const MOVING_ROWS: usize = 20;

/// Each chunk moves from the observed pose at a random constant velocity and turn rate for
/// its first [`MOVING_ROWS`] rows, then holds (`random:SEED`); reseeded on every reset.
#[derive(Clone, Debug)]
pub struct RandomWalk {
    seed: u64,
    rng: ChaCha8Rng,
}

impl RandomWalk {
    /// A walk whose stream starts at `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

/// A uniformly random direction (rejection-free: a normalised cube draw, `z` if degenerate).
fn direction(rng: &mut ChaCha8Rng) -> nalgebra::Vector3<f64> {
    nalgebra::Vector3::new(
        range(rng, -1.0, 1.0),
        range(rng, -1.0, 1.0),
        range(rng, -1.0, 1.0),
    )
    .try_normalize(1e-9)
    .unwrap_or_else(nalgebra::Vector3::z)
}

impl Policy for RandomWalk {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("random:{}", self.seed),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: us_vla_convention(),
            chunk_length: DEFAULT_CHUNK_LENGTH,
            weights_sha256: None,
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.rng = ChaCha8Rng::seed_from_u64(self.seed);
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let state = state_row(observation, us_vla_convention())?;
        let velocity = direction(&mut self.rng) * range(&mut self.rng, 0.0, MAX_DRIFT_M_S);
        let turn = direction(&mut self.rng) * range(&mut self.rng, 0.0, MAX_TURN_RAD_S);
        let q = rpy_to_quaternion([state[3], state[4], state[5]]);
        let actions = (1..=DEFAULT_CHUNK_LENGTH)
            .map(|k| {
                let t = k.min(MOVING_ROWS) as f64 * TICK_PERIOD_S;
                let turned = nalgebra::UnitQuaternion::from_scaled_axis(turn * t) * q;
                let (r, p, y) = turned.euler_angles();
                let mut row: Vec<f64> = (0..3).map(|i| state[i] + velocity[i] * t).collect();
                row.extend([wrap_angle(r), wrap_angle(p), wrap_angle(y)]);
                row
            })
            .collect();
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: us_vla_convention(),
            actions,
        })
    }
}

/// Seeded noise added to every action of another policy.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActionNoise {
    /// Largest offset added to each translation value, m (uniform in `±translation_m`).
    pub translation_m: f64,
    /// Largest offset added to each roll, pitch and yaw value, rad (roll-pitch-yaw policies).
    pub rotation_rad: f64,
    /// Seed of the noise stream.
    pub seed: u64,
}

/// Another policy's chunks with [`ActionNoise`] on every value.
pub struct Noisy {
    inner: Box<dyn Policy>,
    noise: ActionNoise,
    rng: ChaCha8Rng,
}

impl Noisy {
    /// `inner`'s chunks with `noise` added.
    pub fn new(inner: Box<dyn Policy>, noise: ActionNoise) -> Self {
        Self {
            inner,
            noise,
            rng: ChaCha8Rng::seed_from_u64(noise.seed),
        }
    }
}

impl Policy for Noisy {
    fn info(&self) -> PolicyInfo {
        let mut info = self.inner.info();
        info.name = format!(
            "{}+noise({:.1} mm, {:.2} rad)",
            info.name,
            self.noise.translation_m * 1e3,
            self.noise.rotation_rad
        );
        info
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.rng = ChaCha8Rng::seed_from_u64(self.noise.seed);
        self.inner.reset()
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let mut chunk = self.inner.infer(observation)?;
        let rpy = chunk.convention.rotation == RotationConvention::RollPitchYaw;
        let (t, r) = (self.noise.translation_m, self.noise.rotation_rad);
        for row in &mut chunk.actions {
            for (i, v) in row.iter_mut().enumerate() {
                match i {
                    0..3 => *v += range(&mut self.rng, -t, t),
                    3..6 if rpy => *v += range(&mut self.rng, -r, r),
                    _ => {}
                }
            }
        }
        Ok(chunk)
    }

    fn drain_output(&mut self) -> Vec<policy_api::PluginOutputLine> {
        self.inner.drain_output()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Hold;
    use crate::test_support::observation;
    use policy_api::OutputCheck;
    use std::f64::consts::PI;

    const STATE: [f64; 6] = [0.45, 0.0, 0.2, PI, 0.0, 0.0];

    #[test]
    fn a_random_walk_is_well_formed_seeded_and_faster_than_the_free_speed_at_times() {
        let mut a = RandomWalk::new(3);
        let check = OutputCheck::us_vla();
        let chunks: Vec<_> = (0..40)
            .map(|t| a.infer(&observation(t, STATE)).unwrap())
            .collect();
        let mut fastest: f64 = 0.0;
        for c in &chunks {
            check.check(c, &STATE).unwrap();
            let end = &c.actions[DEFAULT_CHUNK_LENGTH - 1];
            let travel = (0..3)
                .map(|i| (end[i] - STATE[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            fastest = fastest.max(travel / (MOVING_ROWS as f64 * TICK_PERIOD_S));
        }
        assert!(fastest > 0.1, "fastest drift {fastest} m/s");
        a.reset().unwrap();
        let again = a.infer(&observation(0, STATE)).unwrap();
        assert_eq!(again.actions, chunks[0].actions);
    }

    #[test]
    fn noise_stays_within_its_bounds_and_replays_after_a_reset() {
        let noise = ActionNoise {
            translation_m: 0.002,
            rotation_rad: 0.01,
            seed: 9,
        };
        let hold = Box::new(Hold::new(us_vla_convention(), DEFAULT_CHUNK_LENGTH));
        let mut noisy = Noisy::new(hold, noise);
        let first = noisy.infer(&observation(0, STATE)).unwrap();
        let mut moved = false;
        for row in &first.actions {
            for i in 0..6 {
                let bound = if i < 3 { 0.002 } else { 0.01 };
                assert!((row[i] - STATE[i]).abs() <= bound, "{row:?}");
                moved |= row[i] != STATE[i];
            }
        }
        assert!(moved);
        noisy.reset().unwrap();
        assert_eq!(
            noisy.infer(&observation(0, STATE)).unwrap().actions,
            first.actions
        );
    }
}
