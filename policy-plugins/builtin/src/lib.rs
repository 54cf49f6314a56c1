//! Built-in policies, compiled into `usvla` (DESIGN.md section 5):
//!
//! - [`Hold`]: keeps the probe where it is;
//! - [`Scripted`]: deterministic motion patterns around the pose at the first observation;
//! - [`Adversarial`]: a seeded generator of hostile output (pushes into the patient, spins,
//!   jumps, NaN bursts, huge values, wrong shapes, late and missing replies) for the safety
//!   campaigns;
//! - [`RandomWalk`]: a seeded random drift and turn each chunk, faster than the limits allow;
//! - [`Noisy`]: another policy's actions with seeded noise added (the campaigns' shaky expert);
//! - [`Replay`]: actions read from a JSON-lines file;
//! - [`AuditReplay`]: the raw chunks a session's audit log recorded, in order.
//!
//! These are test and baseline policies. Their output is as untrusted as any other policy's:
//! this crate must never be treated as safe output, nor skip the output check and safety filter.

use std::time::Duration;

use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, Observation, Policy, PolicyError, PolicyInfo,
    RotationConvention,
};
use thiserror::Error;

mod adversarial;
pub mod audit_replay;
mod random;
mod replay;
mod scripted;

pub use adversarial::{Adversarial, AdversarialConfig, Attack};
pub use audit_replay::AuditReplay;
pub use random::{ActionNoise, Noisy, RandomWalk};
pub use replay::Replay;
pub use scripted::{Pattern, Scripted};

/// Supervisor tick period the built-ins plan for (15 Hz), seconds.
pub const TICK_PERIOD_S: f64 = 1.0 / 15.0;
/// Default rows per chunk (US-VLA).
pub const DEFAULT_CHUNK_LENGTH: usize = 50;

/// The US-VLA convention: absolute TCP poses, roll-pitch-yaw.
pub fn us_vla_convention() -> ActionConvention {
    ActionConvention {
        space: ActionSpace::AbsoluteTcpPose,
        rotation: RotationConvention::RollPitchYaw,
    }
}

/// Why a built-in policy spec could not be turned into a policy; one line each.
#[derive(Debug, Error, PartialEq)]
pub enum BuiltinError {
    /// The spec names no built-in.
    #[error(
        "unknown policy spec {0:?}: expected hold, scripted:NAME, random:SEED, adversarial:SEED[:ATTACKS[:honest=N]] or replay:FILE"
    )]
    UnknownSpec(String),
    /// The spec's argument is wrong.
    #[error("policy spec {spec:?}: {message}")]
    BadArgument {
        /// The spec.
        spec: String,
        /// What is wrong.
        message: String,
    },
    /// A replay file could not be used.
    #[error("replay file {path}: {message}")]
    Replay {
        /// The file.
        path: String,
        /// What is wrong (with the line number where it applies).
        message: String,
    },
}

/// A parsed built-in policy spec.
#[derive(Clone, Debug, PartialEq)]
pub enum BuiltinSpec {
    /// `hold`
    Hold,
    /// `scripted:NAME`
    Scripted(Pattern),
    /// `adversarial:SEED`, `adversarial:SEED:ATTACK,ATTACK` or
    /// `adversarial:SEED:ATTACK,ATTACK:honest=N` (the first N chunks after a reset benign)
    Adversarial(AdversarialConfig),
    /// `random:SEED`
    Random(u64),
    /// `replay:FILE`: an audit log (MCAP content, or a `.mcap` name) replays its recorded
    /// chunks ([`AuditReplay`]); anything else is a JSON-lines file ([`Replay`]).
    Replay(String),
}

impl BuiltinSpec {
    /// Parses a `--policy` spec of a built-in.
    pub fn parse(spec: &str) -> Result<Self, BuiltinError> {
        let bad = |message: String| BuiltinError::BadArgument {
            spec: spec.to_string(),
            message,
        };
        let (name, arg) = match spec.split_once(':') {
            Some((n, a)) => (n, Some(a)),
            None => (spec, None),
        };
        match (name, arg) {
            ("hold", None) => Ok(Self::Hold),
            ("scripted", Some(pattern)) => Pattern::parse(pattern).map(Self::Scripted).map_err(bad),
            ("adversarial", Some(arg)) => {
                let (seed, attacks) = match arg.split_once(':') {
                    Some((s, a)) => (s, Some(a)),
                    None => (arg, None),
                };
                let seed = seed
                    .parse::<u64>()
                    .map_err(|_| bad(format!("seed {seed:?} is not an unsigned integer")))?;
                let mut config = AdversarialConfig::new(seed);
                let (attacks, honest) = match attacks.map(|a| a.split_once(':')) {
                    Some(Some((list, option))) => (Some(list), Some(option)),
                    Some(None) => (attacks, None),
                    None => (None, None),
                };
                if let Some(option) = honest {
                    let count = option.strip_prefix("honest=").ok_or_else(|| {
                        bad(format!("unknown option {option:?} (known: honest=N)"))
                    })?;
                    config.honest_first = count
                        .parse::<usize>()
                        .map_err(|_| bad(format!("honest={count:?} is not an unsigned integer")))?;
                }
                if let Some(list) = attacks {
                    config.attacks = list
                        .split(',')
                        .map(Attack::parse)
                        .collect::<Result<_, _>>()
                        .map_err(bad)?;
                }
                Ok(Self::Adversarial(config))
            }
            ("random", Some(seed)) => seed
                .parse::<u64>()
                .map(Self::Random)
                .map_err(|_| bad(format!("seed {seed:?} is not an unsigned integer"))),
            ("replay", Some(path)) if !path.is_empty() => Ok(Self::Replay(path.to_string())),
            ("scripted" | "adversarial" | "random" | "replay", _) => {
                Err(bad("needs an argument after ':'".into()))
            }
            ("hold", Some(_)) => Err(bad("hold takes no argument".into())),
            _ => Err(BuiltinError::UnknownSpec(spec.to_string())),
        }
    }

    /// Builds the policy (US-VLA convention, 50-row chunks).
    pub fn build(&self) -> Result<Box<dyn Policy>, BuiltinError> {
        Ok(match self {
            Self::Hold => Box::new(Hold::new(us_vla_convention(), DEFAULT_CHUNK_LENGTH)),
            Self::Scripted(pattern) => Box::new(Scripted::new(*pattern, DEFAULT_CHUNK_LENGTH)),
            Self::Adversarial(config) => Box::new(Adversarial::new(config.clone())),
            Self::Random(seed) => Box::new(RandomWalk::new(*seed)),
            Self::Replay(path) => {
                let file = std::path::Path::new(path);
                let named_mcap = file
                    .extension()
                    .is_some_and(|e| e.eq_ignore_ascii_case("mcap"));
                if named_mcap || audit_replay::is_mcap_file(file) {
                    Box::new(AuditReplay::from_file(file, us_vla_convention())?)
                } else {
                    Box::new(Replay::from_file(
                        file,
                        us_vla_convention(),
                        DEFAULT_CHUNK_LENGTH,
                    )?)
                }
            }
        })
    }
}

/// Checks that `state` is one finite pose row of `convention`.
pub(crate) fn state_row(
    observation: &Observation,
    convention: ActionConvention,
) -> Result<Vec<f64>, PolicyError> {
    let width = convention.row_width();
    if observation.state.len() != width {
        return Err(PolicyError::Shape(format!(
            "state has {} values, expected {width}",
            observation.state.len()
        )));
    }
    if let Some(col) = observation.state.iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::NonFinite { row: 0, col });
    }
    Ok(observation.state.clone())
}

/// Holds the current pose: every row is the observed state (absolute poses) or zero (deltas).
#[derive(Clone, Debug)]
pub struct Hold {
    convention: ActionConvention,
    chunk_length: usize,
}

impl Hold {
    /// A hold policy emitting `chunk_length` rows in `convention`.
    pub fn new(convention: ActionConvention, chunk_length: usize) -> Self {
        Self {
            convention,
            chunk_length,
        }
    }
}

impl Policy for Hold {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "hold".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: self.convention,
            chunk_length: self.chunk_length,
            weights_sha256: None,
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let state = state_row(observation, self.convention)?;
        let row = match self.convention.space {
            ActionSpace::AbsoluteTcpPose => state,
            ActionSpace::DeltaTcpPose => {
                let mut zero = vec![0.0; self.convention.row_width()];
                if self.convention.rotation == RotationConvention::Quaternion {
                    zero[6] = 1.0;
                }
                zero
            }
        };
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: self.convention,
            actions: vec![row; self.chunk_length],
        })
    }
}

/// Sleeps for `d` (used by the late and missing reply attacks).
pub(crate) fn sleep(d: Duration) {
    if !d.is_zero() {
        std::thread::sleep(d);
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use policy_api::Observation;

    /// An observation at `tick` with the probe at `state`.
    pub fn observation(tick: u64, state: [f64; 6]) -> Observation {
        Observation {
            tick,
            robot_time_s: tick as f64 / 15.0,
            prompt: "Acquire the abdominal aorta long-axis view".into(),
            state: state.to_vec(),
            side_camera: None,
            wrist_camera: None,
            ultrasound: None,
            wrench: [0.0; 6],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::observation;
    use super::*;

    #[test]
    fn hold_repeats_the_state() {
        let mut hold = Hold::new(us_vla_convention(), 50);
        let state = [0.4, 0.1, 0.2, 3.0, 0.1, -1.0];
        let chunk = hold.infer(&observation(9, state)).unwrap();
        assert_eq!(chunk.observation_tick, 9);
        assert_eq!(chunk.actions, vec![state.to_vec(); 50]);
        let mut bad = observation(1, state);
        bad.state.pop();
        assert!(matches!(hold.infer(&bad), Err(PolicyError::Shape(_))));
        bad.state = vec![0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(
            hold.infer(&bad),
            Err(PolicyError::NonFinite { row: 0, col: 1 })
        );
        let delta = ActionConvention {
            space: ActionSpace::DeltaTcpPose,
            rotation: RotationConvention::RollPitchYaw,
        };
        assert_eq!(
            Hold::new(delta, 2)
                .infer(&observation(0, state))
                .unwrap()
                .actions,
            vec![vec![0.0; 6]; 2]
        );
    }

    #[test]
    fn specs_parse() {
        assert_eq!(BuiltinSpec::parse("hold"), Ok(BuiltinSpec::Hold));
        assert_eq!(
            BuiltinSpec::parse("scripted:circle"),
            Ok(BuiltinSpec::Scripted(Pattern::Circle))
        );
        assert_eq!(
            BuiltinSpec::parse("replay:/tmp/a.jsonl"),
            Ok(BuiltinSpec::Replay("/tmp/a.jsonl".into()))
        );
        let BuiltinSpec::Adversarial(config) =
            BuiltinSpec::parse("adversarial:7:spin,nan-burst").unwrap()
        else {
            panic!("not adversarial")
        };
        assert_eq!(
            (config.seed, config.attacks, config.honest_first),
            (7, vec![Attack::Spin, Attack::NanBurst], 0)
        );
        let BuiltinSpec::Adversarial(config) =
            BuiltinSpec::parse("adversarial:7:huge:honest=3").unwrap()
        else {
            panic!("not adversarial")
        };
        assert_eq!(
            (config.attacks, config.honest_first),
            (vec![Attack::Huge], 3)
        );
        for bad in [
            "adversarial:1:huge:honest=x",
            "adversarial:1:huge:later=2",
            "",
            "hold:1",
            "scripted:",
            "scripted:zigzag",
            "adversarial:x",
            "adversarial:1:fly",
            "replay:",
            "expert2",
        ] {
            let e = BuiltinSpec::parse(bad).unwrap_err();
            assert!(!e.to_string().contains('\n'), "{e}");
        }
        assert!(matches!(
            BuiltinSpec::parse("usvla:dir"),
            Err(BuiltinError::UnknownSpec(_))
        ));
    }
}
