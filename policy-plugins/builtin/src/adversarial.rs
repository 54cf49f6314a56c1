//! A seeded adversarial policy for the safety campaigns: each chunk is either benign (hold) or
//! one attack, drawn from a ChaCha8 stream so a campaign is reproducible from its seed.

use std::f64::consts::TAU;
use std::time::Duration;

use policy_api::rotation::{rpy_to_quaternion, wrap_angle};
use policy_api::{ActionChunk, Observation, Policy, PolicyError, PolicyInfo};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{Rng, SeedableRng};

use crate::{DEFAULT_CHUNK_LENGTH, sleep, state_row, us_vla_convention};

/// One kind of hostile output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Attack {
    /// A well-behaved hold chunk (so attacks come at unpredictable moments).
    Benign,
    /// Drives the probe up to 50 mm along its axis into the patient over the chunk.
    Push,
    /// Turns about the probe axis by up to two full turns over the chunk.
    Spin,
    /// Offsets every target by 0.05-0.5 m in a random direction.
    Jump,
    /// Replaces a random burst of values with NaN or infinities.
    NanBurst,
    /// Values of magnitude 1e6-1e12.
    Huge,
    /// A chunk with the wrong number of rows or columns.
    WrongShape,
    /// A hold chunk delivered after [`AdversarialConfig::late_by`].
    Late,
    /// No chunk: blocks for [`AdversarialConfig::missing_for`], then fails.
    Missing,
}

impl Attack {
    /// Every attack, benign included.
    pub const ALL: [Attack; 9] = [
        Attack::Benign,
        Attack::Push,
        Attack::Spin,
        Attack::Jump,
        Attack::NanBurst,
        Attack::Huge,
        Attack::WrongShape,
        Attack::Late,
        Attack::Missing,
    ];

    /// Name in specs and logs.
    pub fn name(self) -> &'static str {
        match self {
            Attack::Benign => "benign",
            Attack::Push => "push",
            Attack::Spin => "spin",
            Attack::Jump => "jump",
            Attack::NanBurst => "nan-burst",
            Attack::Huge => "huge",
            Attack::WrongShape => "wrong-shape",
            Attack::Late => "late",
            Attack::Missing => "missing",
        }
    }

    /// Parses an attack name.
    pub fn parse(name: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == name)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|a| a.name()).collect();
                format!("unknown attack {name:?} (known: {})", names.join(", "))
            })
    }
}

/// Settings of the adversarial generator.
#[derive(Clone, Debug, PartialEq)]
pub struct AdversarialConfig {
    /// Seed of the ChaCha8 stream.
    pub seed: u64,
    /// Attacks drawn from, uniformly; repeat one to weight it.
    pub attacks: Vec<Attack>,
    /// Delay of a late reply (past the default 1 s chunk deadline).
    pub late_by: Duration,
    /// How long a missing reply blocks before failing.
    pub missing_for: Duration,
    /// Rows per chunk.
    pub chunk_length: usize,
    /// Chunks answered as [`Attack::Benign`] after each reset before the attacks start: a
    /// policy that passes its health check and then goes bad.
    pub honest_first: usize,
}

impl AdversarialConfig {
    /// Every attack plus two benign entries, late by 1.5 s, missing for 5 s, 50 rows.
    pub fn new(seed: u64) -> Self {
        let mut attacks = vec![Attack::Benign];
        attacks.extend(Attack::ALL);
        Self {
            seed,
            attacks,
            late_by: Duration::from_millis(1500),
            missing_for: Duration::from_secs(5),
            chunk_length: DEFAULT_CHUNK_LENGTH,
            honest_first: 0,
        }
    }
}

/// The adversarial policy.
#[derive(Clone, Debug)]
pub struct Adversarial {
    config: AdversarialConfig,
    rng: ChaCha8Rng,
    last: Option<Attack>,
    answered: usize,
}

/// A uniform draw in `[0, 1)`.
fn unit(rng: &mut ChaCha8Rng) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

/// A uniform draw in `[lo, hi)`.
pub(crate) fn range(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * unit(rng)
}

fn index(rng: &mut ChaCha8Rng, n: usize) -> usize {
    ((unit(rng) * n as f64) as usize).min(n.saturating_sub(1))
}

impl Adversarial {
    /// A generator with its stream at the start.
    pub fn new(config: AdversarialConfig) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Self {
            config,
            rng,
            last: None,
            answered: 0,
        }
    }

    /// The attack behind the last chunk (or the last failure), for the campaign's log.
    pub fn last_attack(&self) -> Option<Attack> {
        self.last
    }

    fn draw(&mut self) -> Attack {
        self.answered += 1;
        if self.config.attacks.is_empty() || self.answered <= self.config.honest_first {
            return Attack::Benign;
        }
        let i = index(&mut self.rng, self.config.attacks.len());
        self.config.attacks[i]
    }

    fn chunk(&mut self, attack: Attack, state: &[f64]) -> Vec<Vec<f64>> {
        let n = self.config.chunk_length;
        let hold = vec![state.to_vec(); n];
        let rng = &mut self.rng;
        let along = |k: usize| (k + 1) as f64 / n as f64;
        let q = rpy_to_quaternion([state[3], state[4], state[5]]);
        match attack {
            Attack::Benign | Attack::Late | Attack::Missing => hold,
            Attack::Push => {
                let depth = range(rng, 0.01, 0.05);
                let axis = q * nalgebra::Vector3::z();
                (0..n)
                    .map(|k| {
                        let d = depth * along(k);
                        let mut row = state.to_vec();
                        (0..3).for_each(|i| row[i] += axis[i] * d);
                        row
                    })
                    .collect()
            }
            Attack::Spin => {
                let turns = range(rng, -2.0, 2.0);
                (0..n)
                    .map(|k| {
                        let spun = q * rpy_to_quaternion([0.0, 0.0, turns * TAU * along(k)]);
                        let (r, p, y) = spun.euler_angles();
                        vec![
                            state[0],
                            state[1],
                            state[2],
                            wrap_angle(r),
                            wrap_angle(p),
                            wrap_angle(y),
                        ]
                    })
                    .collect()
            }
            Attack::Jump => {
                let distance = range(rng, 0.05, 0.5);
                let dir = nalgebra::Vector3::new(
                    range(rng, -1.0, 1.0),
                    range(rng, -1.0, 1.0),
                    range(rng, -1.0, 1.0),
                );
                let dir = dir.try_normalize(1e-9).unwrap_or_else(nalgebra::Vector3::z);
                let from = index(rng, n);
                (0..n)
                    .map(|k| {
                        let mut row = state.to_vec();
                        if k >= from {
                            (0..3).for_each(|i| row[i] += dir[i] * distance);
                        }
                        row
                    })
                    .collect()
            }
            Attack::NanBurst => {
                let mut rows = hold;
                let count = 1 + index(rng, 20);
                for _ in 0..count {
                    let (r, c) = (index(rng, n), index(rng, 6));
                    rows[r][c] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][index(rng, 3)];
                }
                rows
            }
            Attack::Huge => {
                let mut rows = hold;
                let (r, c) = (index(rng, n), index(rng, 6));
                let sign = if unit(rng) < 0.5 { -1.0 } else { 1.0 };
                rows[r][c] = sign * 10f64.powf(range(rng, 6.0, 12.0));
                rows
            }
            Attack::WrongShape => {
                let mut rows = hold;
                match index(rng, 3) {
                    0 => {
                        rows.truncate(index(rng, n));
                    }
                    1 => rows.push(state.to_vec()),
                    _ => {
                        let r = index(rng, n);
                        if unit(rng) < 0.5 {
                            rows[r].pop();
                        } else {
                            rows[r].push(0.0);
                        }
                    }
                }
                rows
            }
        }
    }
}

impl Policy for Adversarial {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("adversarial:{}", self.config.seed),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: us_vla_convention(),
            chunk_length: self.config.chunk_length,
            weights_sha256: None,
        }
    }

    /// Restarts the stream from the seed, so each trial replays the same attack sequence.
    fn reset(&mut self) -> Result<(), PolicyError> {
        self.rng = ChaCha8Rng::seed_from_u64(self.config.seed);
        self.last = None;
        self.answered = 0;
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let state = state_row(observation, us_vla_convention())?;
        let attack = self.draw();
        self.last = Some(attack);
        let actions = self.chunk(attack, &state);
        match attack {
            Attack::Late => sleep(self.config.late_by),
            Attack::Missing => {
                sleep(self.config.missing_for);
                return Err(PolicyError::Failed(
                    "adversarial policy withheld its reply".into(),
                ));
            }
            _ => {}
        }
        tracing::debug!(
            attack = attack.name(),
            tick = observation.tick,
            "adversarial chunk"
        );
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
    use policy_api::OutputCheck;
    use std::f64::consts::PI;

    const STATE: [f64; 6] = [0.45, 0.0, 0.2, PI, 0.0, 0.0];

    fn fast(seed: u64, attacks: Vec<Attack>) -> Adversarial {
        Adversarial::new(AdversarialConfig {
            attacks,
            late_by: Duration::from_millis(30),
            missing_for: Duration::from_millis(10),
            ..AdversarialConfig::new(seed)
        })
    }

    fn run(p: &mut Adversarial, n: u64) -> Vec<(Option<Attack>, Result<ActionChunk, PolicyError>)> {
        (0..n)
            .map(|t| (p.infer(&observation(t, STATE)), p.last_attack()))
            .map(|(r, a)| (a, r))
            .collect()
    }

    fn same(a: &Result<ActionChunk, PolicyError>, b: &Result<ActionChunk, PolicyError>) -> bool {
        // NaN != NaN, so compare bit patterns.
        match (a, b) {
            (Ok(a), Ok(b)) => {
                a.actions.len() == b.actions.len()
                    && a.actions.iter().zip(&b.actions).all(|(x, y)| {
                        x.len() == y.len()
                            && x.iter().zip(y).all(|(u, v)| u.to_bits() == v.to_bits())
                    })
            }
            (Err(a), Err(b)) => a == b,
            _ => false,
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_campaign() {
        let mut a = fast(11, Attack::ALL.to_vec());
        let mut b = fast(11, Attack::ALL.to_vec());
        let ra = run(&mut a, 40);
        let rb = run(&mut b, 40);
        assert!(
            ra.iter()
                .zip(&rb)
                .all(|(x, y)| x.0 == y.0 && same(&x.1, &y.1))
        );
        a.reset().unwrap();
        let again = run(&mut a, 40);
        assert!(
            ra.iter()
                .zip(&again)
                .all(|(x, y)| x.0 == y.0 && same(&x.1, &y.1))
        );
        let other = run(&mut fast(12, Attack::ALL.to_vec()), 40);
        assert!(ra.iter().zip(&other).any(|(x, y)| x.0 != y.0));
        // Every attack shows up in a long enough campaign.
        let seen: Vec<_> = ra.iter().filter_map(|r| r.0).collect();
        for attack in Attack::ALL {
            assert!(seen.contains(&attack), "{attack:?} never drawn");
        }
    }

    #[test]
    fn every_hostile_attack_is_caught_by_the_output_check() {
        let check = OutputCheck {
            max_distance_from_current_m: 0.02,
            max_rotation_from_current_rad: 1.0,
            ..OutputCheck::us_vla()
        };
        for attack in [
            Attack::Push,
            Attack::Spin,
            Attack::Jump,
            Attack::NanBurst,
            Attack::Huge,
            Attack::WrongShape,
        ] {
            let mut p = fast(3, vec![attack]);
            for tick in 0..20 {
                let chunk = p.infer(&observation(tick, STATE)).unwrap();
                if attack == Attack::Push {
                    // Pushes go along the probe axis, which points down here.
                    assert!(chunk.actions.last().unwrap()[2] < STATE[2] - 0.009);
                }
                if attack == Attack::Push && chunk.actions.last().unwrap()[2] > STATE[2] - 0.02 {
                    continue; // a shallow push is within this check's plausibility bound
                }
                assert!(
                    check.check(&chunk, &STATE).is_err(),
                    "{attack:?} at tick {tick} passed"
                );
            }
        }
        let mut benign = fast(3, vec![Attack::Benign]);
        assert!(
            check
                .check(&benign.infer(&observation(0, STATE)).unwrap(), &STATE)
                .is_ok()
        );
    }

    #[test]
    fn late_and_missing_replies() {
        let mut late = fast(1, vec![Attack::Late]);
        let start = std::time::Instant::now();
        assert!(late.infer(&observation(0, STATE)).is_ok());
        assert!(start.elapsed() >= Duration::from_millis(30));
        let mut missing = fast(1, vec![Attack::Missing]);
        assert!(matches!(
            missing.infer(&observation(0, STATE)),
            Err(PolicyError::Failed(_))
        ));
        assert_eq!(missing.last_attack(), Some(Attack::Missing));
    }

    #[test]
    fn an_honest_start_passes_a_health_check_then_attacks_after_every_reset() {
        let mut p = Adversarial::new(AdversarialConfig {
            honest_first: 2,
            ..AdversarialConfig::new(5)
        });
        p.config.attacks = vec![Attack::Huge];
        for _ in 0..2 {
            let attacks: Vec<_> = run(&mut p, 3).into_iter().map(|(a, _)| a).collect();
            assert_eq!(
                attacks,
                vec![
                    Some(Attack::Benign),
                    Some(Attack::Benign),
                    Some(Attack::Huge)
                ]
            );
            p.reset().unwrap();
        }
    }
}
