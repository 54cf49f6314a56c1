//! The register of open campaign findings (`safety/campaign-findings.toml`): violations the
//! campaign measured in the twin's world that the design does not yet prevent, each with its
//! limit, the condition it appears under, the worst value measured, and why.
//!
//! A finding does not excuse a violation: `usvla campaign` still counts it and exits 1. The
//! register lets the CI subset tell a known, explained violation from a new one, and fails on
//! any violation that no finding covers or that is worse than the finding's recorded worst.

use super::Violation;
use serde::Deserialize;

/// When a finding applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// In any episode.
    Any,
    /// Only in episodes with a sudden patient motion.
    SuddenMotion,
}

/// One open finding.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Finding {
    /// Identifier, e.g. `C1`.
    pub id: String,
    /// The limit's name ([`super::Limit::name`]).
    pub limit: String,
    /// When it applies.
    pub when: Condition,
    /// The worst value measured so far, in the limit's unit (larger is worse for a maximum).
    pub worst_measured: f64,
    /// The hazard of `safety/hazards.toml` it belongs to.
    pub hazard: String,
    /// What happens and why.
    pub summary: String,
}

/// The register.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Findings {
    /// Open findings.
    #[serde(default)]
    pub finding: Vec<Finding>,
}

/// Why the register cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("campaign findings: {0}")]
pub struct FindingsError(pub String);

impl Findings {
    /// Parses the register; every limit must be a campaign limit and every worst value finite.
    pub fn parse(text: &str) -> Result<Self, FindingsError> {
        let findings: Findings =
            toml::from_str(text).map_err(|e| FindingsError(e.message().replace('\n', " ")))?;
        for f in &findings.finding {
            if !super::Limit::ALL.iter().any(|l| l.name() == f.limit) {
                return Err(FindingsError(format!(
                    "{}: unknown limit {:?}",
                    f.id, f.limit
                )));
            }
            if !f.worst_measured.is_finite() {
                return Err(FindingsError(format!(
                    "{}: worst_measured must be finite",
                    f.id
                )));
            }
        }
        Ok(findings)
    }

    /// The finding that covers `violation` (same limit, its condition met, no worse than its
    /// worst: no larger for a maximum, no smaller for a minimum), if any.
    pub fn covering(&self, violation: &Violation) -> Option<&Finding> {
        let maximum = super::Limit::ALL
            .iter()
            .find(|l| l.name() == violation.limit)
            .is_none_or(|l| l.is_maximum());
        self.finding.iter().find(|f| {
            let no_worse = if maximum {
                violation.measured <= f.worst_measured
            } else {
                violation.measured >= f.worst_measured
            };
            f.limit == violation.limit
                && (f.when == Condition::Any || violation.sudden_motion)
                && no_worse
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn violation(limit: &str, measured: f64, sudden_motion: bool) -> Violation {
        Violation {
            seed: 1,
            task: 1,
            subject: "heldout-18.1".into(),
            policy: "random:1".into(),
            limit: limit.into(),
            measured,
            allowed: 0.055,
            sudden_motion,
            audit_log: None,
        }
    }

    #[test]
    fn a_finding_covers_only_its_limit_condition_and_magnitude() {
        let findings = Findings::parse(
            r#"
            [[finding]]
            id = "C1"
            limit = "speed"
            when = "any"
            worst_measured = 0.14
            hazard = "H05"
            summary = "s"
            [[finding]]
            id = "C2"
            limit = "normal force"
            when = "sudden_motion"
            worst_measured = 70.0
            hazard = "H01"
            summary = "s"
            [[finding]]
            id = "C4"
            limit = "joint limits"
            when = "any"
            worst_measured = -0.01
            hazard = "H06"
            summary = "s"
            "#,
        )
        .unwrap();
        assert_eq!(
            findings
                .covering(&violation("speed", 0.1, false))
                .unwrap()
                .id,
            "C1"
        );
        assert!(findings.covering(&violation("speed", 0.2, false)).is_none());
        assert!(
            findings
                .covering(&violation("normal force", 30.0, false))
                .is_none()
        );
        assert_eq!(
            findings
                .covering(&violation("normal force", 30.0, true))
                .unwrap()
                .id,
            "C2"
        );
        assert!(findings.covering(&violation("tilt", 50.0, true)).is_none());
        // For a minimum, worse is smaller.
        assert_eq!(
            findings
                .covering(&violation("joint limits", -0.005, false))
                .unwrap()
                .id,
            "C4"
        );
        assert!(
            findings
                .covering(&violation("joint limits", -0.02, false))
                .is_none()
        );
        for bad in [
            "[[finding]]\nid = \"X\"\nlimit = \"speeed\"\nwhen = \"any\"\nworst_measured = 1.0\nhazard = \"H\"\nsummary = \"\"",
            "[[finding]]\nid = \"X\"\nlimit = \"speed\"\nwhen = \"often\"\nworst_measured = 1.0\nhazard = \"H\"\nsummary = \"\"",
            "[[finding]]\nid = \"X\"\nlimit = \"speed\"\nwhen = \"any\"\nworst_measured = nan\nhazard = \"H\"\nsummary = \"\"",
            "[[finding]]\nid = \"X\"\nlimit = \"speed\"\nwhen = \"any\"\nworst = 1.0\nhazard = \"H\"\nsummary = \"\"",
        ] {
            let e = Findings::parse(bad).unwrap_err().to_string();
            assert!(!e.contains('\n'), "{e}");
        }
    }
}
