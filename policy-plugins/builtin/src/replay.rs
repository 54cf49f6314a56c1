//! Replays actions from a JSON-lines file.
//!
//! Each non-empty line is either one action row (`[x, y, z, r, p, y]`) or an object with an
//! `actions` array of rows (a recorded chunk, appended in order). The chunk for an observation
//! `n` ticks after the first one (since the last reset) starts at row `n`; past the end the
//! last row is held. Replaying from an audit log is [`crate::AuditReplay`].

use std::path::Path;

use policy_api::{ActionChunk, ActionConvention, Observation, Policy, PolicyError, PolicyInfo};
use serde_json::Value;

use crate::BuiltinError;

/// Largest replay file accepted, bytes.
pub const MAX_FILE_BYTES: u64 = 256 << 20;

/// A replay policy.
#[derive(Clone, Debug)]
pub struct Replay {
    name: String,
    convention: ActionConvention,
    chunk_length: usize,
    rows: Vec<Vec<f64>>,
    first_tick: Option<u64>,
}

fn row(value: &Value, width: usize) -> Result<Vec<f64>, String> {
    let items = value.as_array().ok_or("expected an array of numbers")?;
    if items.len() != width {
        return Err(format!("row has {} values, expected {width}", items.len()));
    }
    items
        .iter()
        .map(|v| {
            v.as_f64()
                .filter(|f| f.is_finite())
                .ok_or_else(|| format!("{v} is not a finite number"))
        })
        .collect()
}

impl Replay {
    /// Parses JSON-lines text; `name` labels errors and the policy.
    pub fn from_jsonl(
        name: &str,
        text: &str,
        convention: ActionConvention,
        chunk_length: usize,
    ) -> Result<Self, BuiltinError> {
        let err = |line: usize, message: String| BuiltinError::Replay {
            path: name.to_string(),
            message: format!("line {line}: {message}"),
        };
        let width = convention.row_width();
        let mut rows = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let value: Value = serde_json::from_str(line).map_err(|e| err(i + 1, e.to_string()))?;
            match &value {
                Value::Array(_) => rows.push(row(&value, width).map_err(|m| err(i + 1, m))?),
                Value::Object(map) => {
                    let chunk = map
                        .get("actions")
                        .and_then(Value::as_array)
                        .ok_or_else(|| err(i + 1, "object without an `actions` array".into()))?;
                    for (r, v) in chunk.iter().enumerate() {
                        rows.push(
                            row(v, width).map_err(|m| err(i + 1, format!("actions[{r}]: {m}")))?,
                        );
                    }
                }
                _ => {
                    return Err(err(
                        i + 1,
                        "expected an action row or an object with `actions`".into(),
                    ));
                }
            }
        }
        if rows.is_empty() {
            return Err(BuiltinError::Replay {
                path: name.to_string(),
                message: "no actions".into(),
            });
        }
        Ok(Self {
            name: name.to_string(),
            convention,
            chunk_length,
            rows,
            first_tick: None,
        })
    }

    /// Reads a JSON-lines file.
    pub fn from_file(
        path: &Path,
        convention: ActionConvention,
        chunk_length: usize,
    ) -> Result<Self, BuiltinError> {
        let shown = path.display().to_string();
        let fail = |message: String| BuiltinError::Replay {
            path: shown.clone(),
            message,
        };
        let size = std::fs::metadata(path)
            .map_err(|e| fail(e.to_string()))?
            .len();
        if size > MAX_FILE_BYTES {
            return Err(fail(format!(
                "{size} bytes exceeds the {MAX_FILE_BYTES} byte limit"
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
        Self::from_jsonl(&shown, &text, convention, chunk_length)
    }

    /// Number of rows loaded.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// True when no rows are loaded (never, for a constructed replay).
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

impl Policy for Replay {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: format!("replay:{}", self.name),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: self.convention,
            chunk_length: self.chunk_length,
            weights_sha256: None,
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.first_tick = None;
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let first = *self.first_tick.get_or_insert(observation.tick);
        let offset = observation.tick.checked_sub(first).ok_or_else(|| {
            PolicyError::Failed(format!(
                "observation tick {} precedes the replay's first tick {first}",
                observation.tick
            ))
        })?;
        let last = self.rows.len() - 1;
        let start = usize::try_from(offset).unwrap_or(usize::MAX);
        let actions = (0..self.chunk_length)
            .map(|k| self.rows[start.saturating_add(k).min(last)].clone())
            .collect();
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: self.convention,
            actions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::observation;
    use crate::us_vla_convention;
    use proptest::prelude::*;

    #[test]
    fn rows_and_chunks_replay_in_tick_order() {
        let text =
            "[0,0,0,0,0,0]\n\n{\"actions\": [[1,0,0,0,0,0],[2,0,0,0,0,0]]}\n[3,0,0,0,0,0.5]\n";
        let mut r = Replay::from_jsonl("t", text, us_vla_convention(), 3).unwrap();
        assert_eq!(r.len(), 4);
        let first = |c: &ActionChunk| c.actions.iter().map(|row| row[0]).collect::<Vec<_>>();
        assert_eq!(
            first(&r.infer(&observation(10, [0.0; 6])).unwrap()),
            vec![0.0, 1.0, 2.0]
        );
        assert_eq!(
            first(&r.infer(&observation(12, [0.0; 6])).unwrap()),
            vec![2.0, 3.0, 3.0]
        );
        assert_eq!(
            first(&r.infer(&observation(99, [0.0; 6])).unwrap()),
            vec![3.0, 3.0, 3.0]
        );
        assert!(r.infer(&observation(3, [0.0; 6])).is_err());
        r.reset().unwrap();
        assert_eq!(
            first(&r.infer(&observation(3, [0.0; 6])).unwrap()),
            vec![0.0, 1.0, 2.0]
        );
    }

    #[test]
    fn bad_files_name_the_line() {
        for (text, needle) in [
            ("[0,0,0,0,0,0]\n[0,0,0]\n", "line 2"),
            ("[0,0,0,0,0,\"x\"]", "line 1"),
            ("{\"acts\": []}", "actions"),
            ("nope", "line 1"),
            ("", "no actions"),
            ("3", "expected"),
        ] {
            let e = Replay::from_jsonl("f", text, us_vla_convention(), 5)
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle) && !e.contains('\n'), "{e}");
        }
        let missing = Replay::from_file(
            Path::new("/nonexistent/replay.jsonl"),
            us_vla_convention(),
            5,
        )
        .unwrap_err();
        assert!(missing.to_string().contains("/nonexistent/replay.jsonl"));
    }

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(text in "\\PC{0,200}") {
            let _ = Replay::from_jsonl("p", &text, us_vla_convention(), 5);
        }
    }
}
