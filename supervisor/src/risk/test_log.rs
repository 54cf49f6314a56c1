//! What a `cargo test` run printed (stdout and stderr together): which test binaries ran and
//! the outcome of each test in them.
//!
//! A binary is named by its `Running` line: `Running unittests src/lib.rs
//! (target/release/deps/safety_qp-0123abcd)` or `Running tests/faults.rs
//! (target/release/deps/faults-4567ef)`; the crate name before the hash and the source path
//! identify the cargo target.

use std::collections::BTreeMap;

/// How one test ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// `... ok`
    Passed,
    /// `... FAILED`
    Failed,
    /// `... ignored`
    Ignored,
}

/// One test binary of the run.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Binary {
    /// The crate name of the target (underscores), from the binary's file name.
    pub crate_name: String,
    /// The target's source file relative to its package, e.g. `src/lib.rs`, `tests/faults.rs`.
    pub source: String,
}

/// The outcomes of a whole run.
#[derive(Debug, Default)]
pub struct TestLog {
    /// Test outcomes by binary and test path.
    pub binaries: BTreeMap<Binary, BTreeMap<String, Outcome>>,
}

impl TestLog {
    /// Parses cargo's output; lines that are neither a `Running` line nor a test result are
    /// skipped. Doc-tests are not attributed to a binary.
    pub fn parse(text: &str) -> Self {
        let mut log = Self::default();
        let mut current: Option<Binary> = None;
        for line in text.lines() {
            let line = line.trim();
            if let Some(rest) = line.strip_prefix("Running ") {
                current = parse_running(rest);
                if let Some(binary) = &current {
                    log.binaries.entry(binary.clone()).or_default();
                }
            } else if line.starts_with("Doc-tests ") {
                current = None;
            } else if let (Some(binary), Some((name, outcome))) = (&current, parse_result(line)) {
                log.binaries
                    .entry(binary.clone())
                    .or_default()
                    .insert(name.to_string(), outcome);
            }
        }
        log
    }

    /// Number of test results recorded.
    pub fn result_count(&self) -> usize {
        self.binaries.values().map(BTreeMap::len).sum()
    }
}

/// `unittests src/lib.rs (/x/deps/safety_qp-0123)` or `tests/faults.rs (/x/deps/faults-4567)`.
fn parse_running(rest: &str) -> Option<Binary> {
    let rest = rest.strip_prefix("unittests ").unwrap_or(rest);
    let (source, binary) = rest.split_once(" (")?;
    let binary = binary.strip_suffix(')')?;
    let file = binary.rsplit(['/', '\\']).next()?;
    let file = file.strip_suffix(".exe").unwrap_or(file);
    let (crate_name, hash) = file.rsplit_once('-')?;
    if crate_name.is_empty() || hash.is_empty() || !hash.chars().all(|c| c.is_ascii_hexdigit()) {
        return None;
    }
    Some(Binary {
        crate_name: crate_name.to_string(),
        source: source.trim().to_string(),
    })
}

/// `test path::name ... ok` (also `FAILED` and `ignored`, with or without a reason).
fn parse_result(line: &str) -> Option<(&str, Outcome)> {
    let rest = line.strip_prefix("test ")?;
    let (name, verdict) = rest.split_once(" ... ")?;
    let outcome = match verdict.split_whitespace().next()? {
        "ok" => Outcome::Passed,
        "FAILED" => Outcome::Failed,
        "ignored" | "ignored," => Outcome::Ignored,
        _ => return None,
    };
    Some((name.trim(), outcome))
}

#[cfg(test)]
mod tests {
    use super::*;

    const LOG: &str = "\
   Compiling supervisor v0.1.0 (/w/supervisor)
    Finished `release` profile [optimized] target(s) in 1m 02s
     Running unittests src/lib.rs (/t/release/deps/safety_qp-0a1b2c3d4e5f6789)

running 3 tests
test filter::tests::blocks ... ok
test limits::tests::defaults ... FAILED
test slow::tests::big ... ignored, heavy
test limits::tests::other has been running for over 60 seconds

     Running tests/faults.rs (/t/release/deps/faults-00ff)
test a_frozen_ultrasound_stops_the_arm ... ok
   Doc-tests safety_qp
test safety-qp/src/lib.rs - (line 5) ... ok
";

    #[test]
    fn binaries_and_outcomes_are_read_and_doc_tests_are_not_attributed() {
        let log = TestLog::parse(LOG);
        let lib = Binary {
            crate_name: "safety_qp".into(),
            source: "src/lib.rs".into(),
        };
        let faults = Binary {
            crate_name: "faults".into(),
            source: "tests/faults.rs".into(),
        };
        assert_eq!(log.binaries.len(), 2);
        let unit = &log.binaries[&lib];
        assert_eq!(unit["filter::tests::blocks"], Outcome::Passed);
        assert_eq!(unit["limits::tests::defaults"], Outcome::Failed);
        assert_eq!(unit["slow::tests::big"], Outcome::Ignored);
        assert!(!unit.contains_key("limits::tests::other"));
        assert_eq!(
            log.binaries[&faults]["a_frozen_ultrasound_stops_the_arm"],
            Outcome::Passed
        );
        assert_eq!(log.result_count(), 4);
    }

    #[test]
    fn junk_never_panics_and_yields_nothing() {
        for text in [
            "",
            "Running",
            "Running x (",
            "Running x (/deps/-)",
            "test x ... ok",
            "Running a (/d/b-zz)\ntest y ... ok",
        ] {
            assert_eq!(TestLog::parse(text).result_count(), 0, "{text:?}");
        }
    }
}
