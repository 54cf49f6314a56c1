//! The hazard analysis as tables: Markdown for the technical file, JSON for programs. With a
//! test log each verifying test carries its outcome.

use std::fmt::Write as _;

use serde::Serialize;

use super::hazards::{Hazard, HazardFile, LimitRef, Risk};
use super::soup::cell;
use super::trace::TestStatus;

/// A risk with its index, for JSON.
#[derive(Serialize)]
struct RiskRow {
    severity: &'static str,
    probability: &'static str,
    index: u8,
}

impl From<Risk> for RiskRow {
    fn from(r: Risk) -> Self {
        Self {
            severity: r.severity.name(),
            probability: r.probability.name(),
            index: r.index(),
        }
    }
}

#[derive(Serialize)]
struct TestRow<'a> {
    test: &'a str,
    status: TestStatus,
}

#[derive(Serialize)]
struct ControlRow<'a> {
    measure: &'a str,
    implemented_by: &'a [String],
    limit: Option<&'a LimitRef>,
    verified_by: Vec<TestRow<'a>>,
}

#[derive(Serialize)]
struct HazardRow<'a> {
    id: &'a str,
    title: &'a str,
    hazardous_situation: &'a str,
    causes: &'a [String],
    harm: &'a str,
    before: RiskRow,
    after: RiskRow,
    acceptable: bool,
    residual_justification: Option<&'a str>,
    controls: Vec<ControlRow<'a>>,
}

#[derive(Serialize)]
struct Table<'a> {
    acceptable_max: u8,
    hazards: Vec<HazardRow<'a>>,
}

fn rows<'a>(file: &'a HazardFile, status: &dyn Fn(&str) -> TestStatus) -> Table<'a> {
    let hazard_row = |h: &'a Hazard| HazardRow {
        id: &h.id,
        title: &h.title,
        hazardous_situation: &h.hazardous_situation,
        causes: &h.causes,
        harm: &h.harm,
        before: h.before.into(),
        after: h.after.into(),
        acceptable: h.after.index() <= file.risk_policy.acceptable_max,
        residual_justification: h.residual_justification.as_deref(),
        controls: h
            .controls
            .iter()
            .map(|c| ControlRow {
                measure: &c.measure,
                implemented_by: &c.implemented_by,
                limit: c.limit.as_ref(),
                verified_by: c
                    .verified_by
                    .iter()
                    .map(|t| TestRow {
                        test: t,
                        status: status(t),
                    })
                    .collect(),
            })
            .collect(),
    };
    Table {
        acceptable_max: file.risk_policy.acceptable_max,
        hazards: file.hazards.iter().map(hazard_row).collect(),
    }
}

/// The table as pretty JSON; `status` gives each verifying test's outcome.
pub fn json(file: &HazardFile, status: &dyn Fn(&str) -> TestStatus) -> String {
    serde_json::to_string_pretty(&rows(file, status)).unwrap_or_default()
}

/// The table as Markdown: the hazards with their risks, then their controls with the code,
/// the limit and the tests.
pub fn markdown(file: &HazardFile, status: &dyn Fn(&str) -> TestStatus) -> String {
    let table = rows(file, status);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Hazard analysis\n\nRisk index = severity rank x probability rank (1-5 each); a \
         residual risk above {} needs a benefit-risk justification.\n",
        table.acceptable_max
    );
    out.push_str(
        "| ID | Hazard | Hazardous situation | Causes | Harm | Risk before | Residual risk |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|\n");
    let risk = |r: &RiskRow| format!("{} / {} ({})", r.severity, r.probability, r.index);
    for h in &table.hazards {
        let residual = match (h.acceptable, h.residual_justification) {
            (true, _) => risk(&h.after),
            (false, Some(j)) => format!("{}; accepted: {j}", risk(&h.after)),
            (false, None) => format!("{}; **not acceptable**", risk(&h.after)),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} |",
            cell(h.id),
            cell(h.title),
            cell(h.hazardous_situation),
            cell(&h.causes.join("; ")),
            cell(h.harm),
            risk(&h.before),
            cell(&residual)
        );
    }
    out.push_str(
        "\n| ID | Risk control | Implemented by | Limit (DESIGN.md section 4) | Verified by |\n",
    );
    out.push_str("|---|---|---|---|---|\n");
    for h in &table.hazards {
        for (k, c) in h.controls.iter().enumerate() {
            let items: Vec<String> = c.implemented_by.iter().map(|i| format!("`{i}`")).collect();
            let limit = c
                .limit
                .map(|l| format!("`{}` = {} {}", l.field, l.default, l.unit))
                .unwrap_or_else(|| "-".into());
            let tests: Vec<String> = c
                .verified_by
                .iter()
                .map(|t| {
                    let mark = match t.status {
                        TestStatus::Passed => " (passed)",
                        TestStatus::Failed => " (**failed**)",
                        TestStatus::Ignored => " (**ignored**)",
                        TestStatus::NotRun => " (**not run**)",
                        TestStatus::NotChecked => "",
                    };
                    format!("`{}`{mark}", t.test)
                })
                .collect();
            let _ = writeln!(
                out,
                "| {}.{} | {} | {} | {} | {} |",
                cell(h.id),
                k + 1,
                cell(c.measure),
                cell(&items.join("<br>")),
                cell(&limit),
                cell(&tests.join("<br>"))
            );
        }
    }
    out
}
