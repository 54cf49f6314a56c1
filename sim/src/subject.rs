//! Subjects: a seeded family of virtual patients parameterised by BMI, and the three held-out
//! evaluation subjects (BMI 18.1, 22.9, 26.0) that no training seed can produce.

use crate::geometry::{jitter, rng, uniform};
use thiserror::Error;

/// Seeds of the held-out subjects have this bit set; training seeds never do (see
/// [`Subject::training`]), so the two families cannot coincide.
const HELD_OUT_BIT: u64 = 1 << 63;

/// BMI of the three held-out evaluation subjects, as in the US-VLA paper.
pub const HELD_OUT_BMIS: [f64; 3] = [18.1, 22.9, 26.0];

/// Names of the three held-out subjects.
pub const HELD_OUT_NAMES: [&str; 3] = ["heldout-18.1", "heldout-22.9", "heldout-26.0"];

/// Breathing of one subject: a raised-cosine cycle `s(t) in [0, 1]` (0 end-expiration, 1 full
/// inspiration) that moves the organs caudally and lifts the anterior surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Breathing {
    /// Breathing rate, Hz (0.2-0.3).
    pub frequency_hz: f64,
    /// Craniocaudal organ excursion at full inspiration, m (0.010-0.020).
    pub organ_amplitude_m: f64,
    /// Anterior surface rise at full inspiration, m (a few mm).
    pub surface_amplitude_m: f64,
    /// Phase offset of the cycle, rad.
    pub phase_rad: f64,
}

impl Breathing {
    /// Breathing state `s(t)` in `[0, 1]`.
    pub fn state(&self, time_s: f64) -> f64 {
        0.5 * (1.0 - (std::f64::consts::TAU * self.frequency_hz * time_s + self.phase_rad).cos())
    }
}

/// One virtual patient: body shape, layers, tissue mechanics and breathing. The organ layout is
/// derived from these numbers and the seed by [`crate::Anatomy::new`].
#[derive(Clone, Debug, PartialEq)]
pub struct Subject {
    /// Name, e.g. `heldout-22.9` or `train-17`.
    pub name: String,
    /// Internal seed (held-out seeds have the top bit set, training seeds never).
    pub seed: u64,
    /// Body-mass index, kg/m^2.
    pub bmi: f64,
    /// Half of the torso width (left-right), m.
    pub half_width_m: f64,
    /// Torso depth from the bed to the anterior midline, m.
    pub depth_m: f64,
    /// Subcutaneous fat thickness, m.
    pub fat_m: f64,
    /// Abdominal wall muscle thickness, m.
    pub muscle_m: f64,
    /// Small-indentation skin stiffness, N/mm (0.2-2).
    pub stiffness_n_per_mm: f64,
    /// Normal damping of the tissue, N·s/m.
    pub damping_n_s_m: f64,
    /// Coulomb friction coefficient of the gel-covered skin.
    pub friction: f64,
    /// Breathing parameters.
    pub breathing: Breathing,
}

/// Why a subject name could not be understood.
#[derive(Debug, Error, PartialEq)]
pub enum SubjectError {
    /// The name is neither `heldout-<bmi>` with a known BMI nor `train-<seed>`.
    #[error(
        "unknown subject '{0}': use heldout-18.1, heldout-22.9, heldout-26.0, train-<seed> or train-<seed>-bmi<bmi>"
    )]
    Unknown(String),
}

impl Subject {
    /// The three held-out evaluation subjects.
    pub fn held_out() -> Vec<Subject> {
        (0..3)
            .map(|i| Self::held_out_index(i).expect("index below 3"))
            .collect()
    }

    fn held_out_index(index: usize) -> Option<Subject> {
        let bmi = *HELD_OUT_BMIS.get(index)?;
        let seed = HELD_OUT_BIT | (0x5EED_0000 + index as u64);
        Some(Self::generate(HELD_OUT_NAMES[index].to_string(), seed, bmi))
    }

    /// A training subject from any `seed`; its BMI is drawn from the seed in 17-33. The internal
    /// seed never has the held-out bit, so no training seed can produce a held-out subject.
    pub fn training(seed: u64) -> Subject {
        let internal = crate::geometry::mix64(seed ^ 0x7A11_5EED) & !HELD_OUT_BIT;
        let mut r = rng(internal ^ 0xB1);
        let bmi = uniform(&mut r, 17.0, 33.0);
        Self::generate(format!("train-{seed}"), internal, bmi)
    }

    /// A training subject from `seed` with a chosen BMI (clamped to 15-40, rounded to 0.1);
    /// named `train-<seed>-bmi<bmi>`.
    pub fn training_with_bmi(seed: u64, bmi: f64) -> Subject {
        let internal = crate::geometry::mix64(seed ^ 0x7A11_5EED) & !HELD_OUT_BIT;
        let bmi = if bmi.is_finite() {
            (bmi.clamp(15.0, 40.0) * 10.0).round() / 10.0
        } else {
            22.0
        };
        Self::generate(format!("train-{seed}-bmi{bmi:.1}"), internal, bmi)
    }

    /// Parses `heldout-18.1`, `heldout-22.9`, `heldout-26.0`, `train-<seed>` or
    /// `train-<seed>-bmi<bmi>` (BMI 15-40).
    pub fn from_name(name: &str) -> Result<Subject, SubjectError> {
        if let Some(index) = HELD_OUT_NAMES.iter().position(|n| *n == name) {
            return Self::held_out_index(index).ok_or_else(|| SubjectError::Unknown(name.into()));
        }
        if let Some(rest) = name.strip_prefix("train-") {
            if let Ok(seed) = rest.parse::<u64>() {
                return Ok(Self::training(seed));
            }
            if let Some((seed, bmi)) = rest.split_once("-bmi")
                && let (Ok(seed), Ok(bmi)) = (seed.parse::<u64>(), bmi.parse::<f64>())
                && (15.0..=40.0).contains(&bmi)
            {
                return Ok(Self::training_with_bmi(seed, bmi));
            }
        }
        Err(SubjectError::Unknown(name.chars().take(64).collect()))
    }

    /// Whether this is one of the three held-out subjects.
    pub fn is_held_out(&self) -> bool {
        self.seed & HELD_OUT_BIT != 0
    }

    fn generate(name: String, seed: u64, bmi: f64) -> Subject {
        let mut r = rng(seed);
        let over = bmi - 18.0;
        let fat_m = (0.0085 + 0.0022 * over + jitter(&mut r, 0.002)).max(0.004);
        let half_width_m = 0.126 + 0.0045 * over + jitter(&mut r, 0.005);
        let depth_m = 0.18 + 0.006 * over + jitter(&mut r, 0.006);
        let muscle_m = 0.010 + jitter(&mut r, 0.002);
        let stiffness_n_per_mm = (1.9 - 0.11 * over + jitter(&mut r, 0.15)).clamp(0.2, 2.0);
        let damping_n_s_m = 40.0 * stiffness_n_per_mm.sqrt();
        let friction = uniform(&mut r, 0.1, 0.3);
        let breathing = Breathing {
            frequency_hz: uniform(&mut r, 0.2, 0.3),
            organ_amplitude_m: uniform(&mut r, 0.010, 0.020),
            surface_amplitude_m: uniform(&mut r, 0.002, 0.004),
            phase_rad: uniform(&mut r, 0.0, std::f64::consts::TAU),
        };
        Subject {
            name,
            seed,
            bmi,
            half_width_m,
            depth_m,
            fat_m,
            muscle_m,
            stiffness_n_per_mm,
            damping_n_s_m,
            friction,
            breathing,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn held_out_subjects_are_fixed_and_distinct() {
        let subjects = Subject::held_out();
        assert_eq!(subjects.len(), 3);
        for (s, bmi) in subjects.iter().zip(HELD_OUT_BMIS) {
            assert!(s.is_held_out());
            assert_eq!(s.bmi, bmi);
            assert_eq!(Subject::from_name(&s.name).unwrap(), *s);
        }
        assert!(subjects[0].fat_m < subjects[1].fat_m && subjects[1].fat_m < subjects[2].fat_m);
        assert!(subjects[0].depth_m < subjects[2].depth_m);
    }

    #[test]
    fn training_seeds_never_give_a_held_out_subject() {
        let held = Subject::held_out();
        for seed in 0..20_000u64 {
            let s = Subject::training(seed);
            assert!(!s.is_held_out());
            assert!(held.iter().all(|h| h.seed != s.seed && h.fat_m != s.fat_m));
            assert!((0.2..=2.0).contains(&s.stiffness_n_per_mm));
            assert!((0.2..=0.3).contains(&s.breathing.frequency_hz));
        }
        assert_ne!(Subject::training(1), Subject::training(2));
        assert_eq!(Subject::training(7), Subject::training(7));
        let chosen = Subject::training_with_bmi(7, 31.04);
        assert_eq!(chosen.bmi, 31.0);
        assert_eq!(Subject::from_name(&chosen.name), Ok(chosen.clone()));
        assert!(Subject::from_name("train-7-bmi99").is_err());
    }

    proptest! {
        #[test]
        fn any_name_parses_or_fails_cleanly(name in ".{0,40}") {
            match Subject::from_name(&name) {
                Ok(s) => prop_assert_eq!(Subject::from_name(&s.name), Ok(s.clone())),
                Err(SubjectError::Unknown(_)) => {}
            }
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
            let name = String::from_utf8_lossy(&bytes);
            let _ = Subject::from_name(&name);
        }
    }
}
