//! The hazard file `safety/hazards.toml`: hazards in the manner of ISO 14971, each with its
//! causes, harm, risk before and after control, and the risk controls with the code that
//! implements them, the limit of DESIGN.md section 4 they enforce and the tests that verify them.
//!
//! This module parses and checks the file's own consistency (ids, scales, risk reduction,
//! acceptability); [`super::trace`] checks its references against the code and a test log.

use std::collections::BTreeSet;
use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::RiskError;

/// Severity of a harm, in ISO 14971's customary five-level scale (rank 1 to 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Inconvenience or temporary discomfort.
    Negligible,
    /// Temporary injury or impairment not needing professional medical intervention.
    Minor,
    /// Injury or impairment needing professional medical intervention.
    Serious,
    /// Permanent impairment or life-threatening injury.
    Critical,
    /// Death.
    Catastrophic,
}

/// Probability of the harm occurring over a session, in five levels (rank 1 to 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Probability {
    /// Below one session in a million.
    Improbable,
    /// One session in ten thousand to one in a million.
    Remote,
    /// One session in a hundred to one in ten thousand.
    Occasional,
    /// One session in ten to one in a hundred.
    Probable,
    /// More often than one session in ten.
    Frequent,
}

impl Severity {
    /// Rank on the 1-5 scale.
    pub fn rank(self) -> u8 {
        self as u8 + 1
    }

    /// The level's name as the file spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Negligible => "negligible",
            Self::Minor => "minor",
            Self::Serious => "serious",
            Self::Critical => "critical",
            Self::Catastrophic => "catastrophic",
        }
    }
}

impl Probability {
    /// Rank on the 1-5 scale.
    pub fn rank(self) -> u8 {
        self as u8 + 1
    }

    /// The level's name as the file spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Improbable => "improbable",
            Self::Remote => "remote",
            Self::Occasional => "occasional",
            Self::Probable => "probable",
            Self::Frequent => "frequent",
        }
    }
}

/// A risk: the severity of the harm and the probability of its occurrence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Risk {
    /// How bad the harm is.
    pub severity: Severity,
    /// How likely it is.
    pub probability: Probability,
}

impl Risk {
    /// The risk index: severity rank times probability rank, 1 to 25.
    pub fn index(self) -> u8 {
        self.severity.rank() * self.probability.rank()
    }
}

impl fmt::Display for Risk {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} / {} ({})",
            self.severity.name(),
            self.probability.name(),
            self.index()
        )
    }
}

/// The manufacturer's acceptability criterion from the risk-management plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskPolicy {
    /// Largest residual risk index accepted without a benefit-risk justification.
    pub acceptable_max: u8,
}

/// A limit of DESIGN.md section 4 that a control enforces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitRef {
    /// Dotted path of the field in `safety_qp::Limits`, e.g. `force.hard_max_n`.
    pub field: String,
    /// The default DESIGN.md section 4 gives, in the field's units; checked against
    /// `Limits::default()`.
    pub default: f64,
    /// The field's unit, for the table.
    pub unit: String,
}

/// A risk control measure.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Control {
    /// What the control does.
    pub measure: String,
    /// Code items that implement it: `path/to/file.rs::Item` or `path/to/file.rs::Type::method`.
    pub implemented_by: Vec<String>,
    /// The limit it enforces, where it enforces one.
    #[serde(default)]
    pub limit: Option<LimitRef>,
    /// Tests that verify it, as `package --lib path::to::test`, `package --test target
    /// path::to::test` or `package --bin name path::to::test` (the arguments of `cargo test`).
    pub verified_by: Vec<String>,
}

/// One hazard with its risk analysis and controls.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hazard {
    /// Short unique id, e.g. `H01`.
    pub id: String,
    /// The hazard, in a few words.
    pub title: String,
    /// The sequence of events that exposes the patient or operator to it.
    pub hazardous_situation: String,
    /// Foreseeable causes.
    pub causes: Vec<String>,
    /// The harm that may follow.
    pub harm: String,
    /// Risk before any control.
    pub before: Risk,
    /// Residual risk with every control in place.
    pub after: Risk,
    /// Why a residual risk above the acceptability criterion is outweighed by the benefit.
    #[serde(default)]
    pub residual_justification: Option<String>,
    /// The risk controls.
    #[serde(default, rename = "control")]
    pub controls: Vec<Control>,
}

/// The whole hazard file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HazardFile {
    /// The acceptability criterion.
    pub risk_policy: RiskPolicy,
    /// The hazards, in the file's order.
    #[serde(rename = "hazard")]
    pub hazards: Vec<Hazard>,
}

impl HazardFile {
    /// Reads and parses a hazard file; unknown fields and bad levels are one-line errors.
    pub fn load(path: &Path) -> Result<Self, RiskError> {
        let text = std::fs::read_to_string(path).map_err(|e| RiskError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::parse(&text).map_err(|reason| RiskError::Parse {
            path: path.display().to_string(),
            reason,
        })
    }

    /// Parses hazard TOML; the error is one line.
    pub fn parse(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| e.message().replace('\n', " "))
    }

    /// Problems of the file on its own, one line each: duplicate or empty ids, hazards
    /// without controls, controls without code or tests, risks that controls raise, residual
    /// risks above the criterion without a justification.
    pub fn structural_problems(&self) -> Vec<String> {
        let mut problems = Vec::new();
        let mut ids = BTreeSet::new();
        if self.hazards.is_empty() {
            problems.push("the file lists no hazard".to_string());
        }
        if !(1..=25).contains(&self.risk_policy.acceptable_max) {
            problems.push(format!(
                "risk_policy.acceptable_max is {}, not a risk index of 1 to 25",
                self.risk_policy.acceptable_max
            ));
        }
        for hazard in &self.hazards {
            let id = &hazard.id;
            if id.trim().is_empty() {
                problems.push(format!("hazard {:?} has an empty id", hazard.title));
            } else if !ids.insert(id.as_str()) {
                problems.push(format!("hazard id {id} is used twice"));
            }
            for (field, text) in [
                ("title", &hazard.title),
                ("hazardous_situation", &hazard.hazardous_situation),
                ("harm", &hazard.harm),
            ] {
                if text.trim().is_empty() {
                    problems.push(format!("hazard {id}: {field} is empty"));
                }
            }
            if hazard.causes.is_empty() {
                problems.push(format!("hazard {id} names no cause"));
            }
            if hazard.controls.is_empty() {
                problems.push(format!("hazard {id} has no risk control"));
            }
            if hazard.after.severity > hazard.before.severity
                || hazard.after.probability > hazard.before.probability
            {
                problems.push(format!(
                    "hazard {id}: the residual risk ({}) is above the risk before control ({})",
                    hazard.after, hazard.before
                ));
            }
            let acceptable = hazard.after.index() <= self.risk_policy.acceptable_max;
            let justified = hazard
                .residual_justification
                .as_deref()
                .is_some_and(|j| !j.trim().is_empty());
            if !acceptable && !justified {
                problems.push(format!(
                    "hazard {id}: residual risk {} exceeds the acceptable {} and has no \
                     residual_justification",
                    hazard.after.index(),
                    self.risk_policy.acceptable_max
                ));
            }
            for (k, control) in hazard.controls.iter().enumerate() {
                let name = format!("hazard {id} control {}", k + 1);
                if control.measure.trim().is_empty() {
                    problems.push(format!("{name}: measure is empty"));
                }
                if control.implemented_by.is_empty() {
                    problems.push(format!("{name} names no implementing item"));
                }
                if control.verified_by.is_empty() {
                    problems.push(format!("{name} names no verifying test"));
                }
            }
        }
        problems
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[risk_policy]
acceptable_max = 6

[[hazard]]
id = "H01"
title = "Excess force"
hazardous_situation = "The probe presses too hard."
causes = ["A policy pushes down."]
harm = "Bruising."
before = { severity = "serious", probability = "probable" }
after = { severity = "serious", probability = "improbable" }

[[hazard.control]]
measure = "The QP bounds the force."
implemented_by = ["safety-qp/src/verifier.rs::verify"]
limit = { field = "force.hard_max_n", default = 20.0, unit = "N" }
verified_by = ["safety-qp --test rows contact_force_binds_near_the_hard_maximum"]
"#;

    #[test]
    fn a_good_file_parses_and_has_no_structural_problem() {
        let file = HazardFile::parse(GOOD).unwrap();
        assert_eq!(file.hazards[0].controls.len(), 1);
        assert_eq!(file.hazards[0].before.index(), 12);
        assert_eq!(file.hazards[0].after.index(), 3);
        assert_eq!(
            file.hazards[0].after.to_string(),
            "serious / improbable (3)"
        );
        assert_eq!(file.structural_problems(), Vec::<String>::new());
    }

    #[test]
    fn unknown_fields_and_levels_are_one_line_errors() {
        let unknown = GOOD.replace("harm = ", "harms = ");
        let e = HazardFile::parse(&unknown).unwrap_err();
        assert!(e.contains("harms") && !e.contains('\n'), "{e}");
        let level = GOOD.replace("\"probable\"", "\"likely\"");
        let e = HazardFile::parse(&level).unwrap_err();
        assert!(e.contains("likely") && !e.contains('\n'), "{e}");
    }

    #[test]
    fn missing_controls_raised_risks_and_unjustified_residuals_are_problems() {
        let mut file = HazardFile::parse(GOOD).unwrap();
        let mut second = file.hazards[0].clone();
        second.controls.clear();
        second.after = Risk {
            severity: Severity::Critical,
            probability: Probability::Probable,
        };
        file.hazards.push(second);
        file.hazards[0].controls[0].verified_by.clear();
        let problems = file.structural_problems();
        let expect = [
            "hazard id H01 is used twice",
            "hazard H01 has no risk control",
            "the residual risk (critical / probable (16)) is above the risk before control",
            "residual risk 16 exceeds the acceptable 6 and has no residual_justification",
            "hazard H01 control 1 names no verifying test",
        ];
        for e in expect {
            assert!(
                problems.iter().any(|p| p.contains(e)),
                "{e} not in {problems:#?}"
            );
        }
    }
}
