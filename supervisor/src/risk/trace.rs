//! Traceability: every reference of the hazard file checked against the workspace (the items
//! exist, the tests exist, the limits equal `safety_qp::Limits::default()`) and, given a CI
//! test log, against what ran.

use std::collections::BTreeMap;

use serde::Serialize;

use super::hazards::{Control, HazardFile, LimitRef};
use super::source;
use super::test_log::{Binary, Outcome, TestLog};
use super::workspace::{Package, Target, Workspace};

/// What the test log says of a verifying test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TestStatus {
    /// It ran and passed.
    Passed,
    /// It ran and failed.
    Failed,
    /// It was compiled but ignored.
    Ignored,
    /// Its binary ran, or should have, but the test is not in the log.
    NotRun,
    /// No test log was given.
    NotChecked,
}

/// Which target of a package a test lives in.
#[derive(Clone, Debug, PartialEq, Eq)]
enum TargetRef {
    Lib,
    Test(String),
    Bin(String),
}

/// A verifying test as the hazard file names it: the arguments of `cargo test`,
/// `package --lib path`, `package --test target path` or `package --bin name path`.
#[derive(Clone, Debug, PartialEq, Eq)]
struct TestRef {
    package: String,
    target: TargetRef,
    path: String,
}

impl TestRef {
    fn parse(text: &str) -> Result<Self, String> {
        let words: Vec<&str> = text.split_whitespace().collect();
        let (package, target, path) = match words.as_slice() {
            [package, "--lib", path] => (package, TargetRef::Lib, path),
            [package, "--test", target, path] => {
                (package, TargetRef::Test(target.to_string()), path)
            }
            [package, "--bin", target, path] => (package, TargetRef::Bin(target.to_string()), path),
            _ => {
                return Err(format!(
                    "test {text:?} is not `PACKAGE --lib PATH`, `PACKAGE --test TARGET PATH` or \
                     `PACKAGE --bin NAME PATH`"
                ));
            }
        };
        Ok(Self {
            package: package.to_string(),
            target,
            path: path.to_string(),
        })
    }
}

/// Checks references against one workspace, and tests against one log if given.
pub struct Tracer<'a> {
    workspace: &'a Workspace,
    log: Option<&'a TestLog>,
    default_limits: serde_json::Value,
}

impl<'a> Tracer<'a> {
    /// A tracer over `workspace`, with the outcomes of `log` if given.
    pub fn new(workspace: &'a Workspace, log: Option<&'a TestLog>) -> Self {
        Self {
            workspace,
            log,
            default_limits: serde_json::to_value(safety_qp::Limits::default())
                .unwrap_or(serde_json::Value::Null),
        }
    }

    /// Every problem of the file: its structural ones, then each reference that does not
    /// resolve, each limit that disagrees with the code, and each test that did not pass in
    /// the log. One line each; empty when the file is traceable.
    pub fn problems(&self, file: &HazardFile) -> Vec<String> {
        let mut problems = file.structural_problems();
        if let Some(log) = self.log
            && log.result_count() == 0
        {
            problems.push("the test log holds no test results".to_string());
        }
        for hazard in &file.hazards {
            for (k, control) in hazard.controls.iter().enumerate() {
                let name = format!("hazard {} control {}", hazard.id, k + 1);
                problems.extend(
                    self.control_problems(control)
                        .into_iter()
                        .map(|p| format!("{name}: {p}")),
                );
            }
        }
        problems
    }

    fn control_problems(&self, control: &Control) -> Vec<String> {
        let mut problems = Vec::new();
        for item in &control.implemented_by {
            if let Err(e) = self.check_item(item) {
                problems.push(e);
            }
        }
        if let Some(limit) = &control.limit
            && let Err(e) = self.check_limit(limit)
        {
            problems.push(e);
        }
        for test in &control.verified_by {
            match self.test_status(test) {
                Err(e) => problems.push(e),
                Ok(TestStatus::Passed | TestStatus::NotChecked) => {}
                Ok(TestStatus::Failed) => problems.push(format!("test `{test}` failed in the log")),
                Ok(TestStatus::Ignored) => {
                    problems.push(format!("test `{test}` was ignored in the log"))
                }
                Ok(TestStatus::NotRun) => {
                    problems.push(format!("test `{test}` did not run in the log"))
                }
            }
        }
        problems
    }

    /// Checks `path/to/file.rs::Item` (or `::Type::member`), the path relative to the
    /// workspace root.
    pub fn check_item(&self, reference: &str) -> Result<(), String> {
        let (file, item) = reference
            .split_once(".rs::")
            .map(|(f, i)| (format!("{f}.rs"), i))
            .ok_or_else(|| format!("item {reference:?} is not `path/to/file.rs::Item`"))?;
        let path = self.workspace.root.join(&file);
        if !path.is_file() {
            return Err(format!("item {reference}: no file {file}"));
        }
        source::find_item(&path, item).map_err(|e| format!("item {reference}: {e}"))
    }

    /// Checks that a limit names a field of `safety_qp::Limits` whose default is the stated
    /// DESIGN.md value.
    pub fn check_limit(&self, limit: &LimitRef) -> Result<(), String> {
        let mut value = &self.default_limits;
        for key in limit.field.split('.') {
            value = value.get(key).ok_or_else(|| {
                format!("limit {} is not a field of safety_qp::Limits", limit.field)
            })?;
        }
        let actual = value
            .as_f64()
            .ok_or_else(|| format!("limit {} is not a number", limit.field))?;
        if actual == limit.default {
            Ok(())
        } else {
            Err(format!(
                "limit {} defaults to {actual} in the code, not the {} {} the file states",
                limit.field, limit.default, limit.unit
            ))
        }
    }

    /// Resolves a verifying test to its source and, with a log, to its outcome.
    pub fn test_status(&self, reference: &str) -> Result<TestStatus, String> {
        let test = TestRef::parse(reference)?;
        let package = self
            .workspace
            .member(&test.package)
            .ok_or_else(|| format!("test `{reference}`: no workspace package {}", test.package))?;
        let target = package
            .targets
            .iter()
            .find(|t| match &test.target {
                TargetRef::Lib => t.is("lib"),
                TargetRef::Test(name) => t.is("test") && &t.name == name,
                TargetRef::Bin(name) => t.is("bin") && &t.name == name,
            })
            .ok_or_else(|| format!("test `{reference}`: {} has no such target", package.name))?;
        source::find_test(&target.src_path, &test.path)
            .map_err(|e| format!("test `{reference}`: {e}"))?;
        let Some(log) = self.log else {
            return Ok(TestStatus::NotChecked);
        };
        let outcome = self
            .log_binary(log, package, target)
            .map_err(|e| format!("test `{reference}`: {e}"))?
            .and_then(|results| results.get(&test.path).copied());
        Ok(match outcome {
            Some(Outcome::Passed) => TestStatus::Passed,
            Some(Outcome::Failed) => TestStatus::Failed,
            Some(Outcome::Ignored) => TestStatus::Ignored,
            None => TestStatus::NotRun,
        })
    }

    /// The log's results for a target, refusing a binary that two members' targets could
    /// have produced.
    fn log_binary<'l>(
        &self,
        log: &'l TestLog,
        package: &Package,
        target: &Target,
    ) -> Result<Option<&'l BTreeMap<String, Outcome>>, String> {
        let produced_by = |binary: &Binary, p: &Package, t: &Target| {
            t.crate_name() == binary.crate_name && p.dir().join(&binary.source) == t.src_path
        };
        let Some((binary, results)) = log
            .binaries
            .iter()
            .find(|(binary, _)| produced_by(binary, package, target))
        else {
            return Ok(None);
        };
        let candidates = self
            .workspace
            .member_packages()
            .flat_map(|p| p.targets.iter().map(move |t| (p, t)))
            .filter(|(p, t)| produced_by(binary, p, t))
            .count();
        if candidates > 1 {
            return Err(format!(
                "the log's binary {} ({}) could be any of {candidates} members' targets",
                binary.crate_name, binary.source
            ));
        }
        Ok(Some(results))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_references_are_the_arguments_of_cargo_test() {
        assert_eq!(
            TestRef::parse("safety-qp --lib filter::tests::x").unwrap(),
            TestRef {
                package: "safety-qp".into(),
                target: TargetRef::Lib,
                path: "filter::tests::x".into()
            }
        );
        assert_eq!(
            TestRef::parse("system-tests --test faults a_b")
                .unwrap()
                .target,
            TargetRef::Test("faults".into())
        );
        for bad in [
            "",
            "safety-qp",
            "safety-qp --lib",
            "p --test t",
            "p --doc x",
            "p --lib a b",
        ] {
            let e = TestRef::parse(bad).unwrap_err();
            assert!(!e.contains('\n'), "{e}");
        }
    }
}
