//! The JSON-lines interface of `usvla safety filter`, the schemas of `usvla safety schema`, and
//! the bit-for-bit replay comparison the audit log uses.

use safety_qp::{
    ChunkDecision, Decision, FilterSettings, FilterState, Limits, LimitsError, Pose, SafetyFilter,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// What the filter is asked to decide.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Nominal {
    /// One step `[dx, dy, dz, rx, ry, rz]` from the last commanded pose (m, rad). Any length
    /// is accepted here; the filter refuses malformed steps itself.
    Step(Vec<f64>),
    /// A chunk of absolute TCP poses, base frame.
    Chunk(Vec<Pose>),
}

/// One request line: `{"state": ..., "limits": ..., "nominal": ...}` (limits and settings
/// default when absent).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FilterRequest {
    /// Filter input state.
    pub state: FilterState,
    /// Limits to enforce.
    #[serde(default)]
    pub limits: Limits,
    /// Solver settings.
    #[serde(default)]
    pub settings: FilterSettings,
    /// The nominal input.
    pub nominal: Nominal,
}

/// One response line.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FilterResponse {
    /// Decision for a step.
    Tick(Box<Decision>),
    /// Decision for a chunk.
    Chunk(Box<ChunkDecision>),
    /// The line could not be processed.
    Error {
        /// 1-based input line number.
        line: usize,
        /// One-line reason.
        error: String,
    },
}

impl FilterRequest {
    /// Runs a fresh filter on the request.
    pub fn evaluate(&self) -> Result<FilterResponse, LimitsError> {
        let mut filter = SafetyFilter::new(self.limits.clone(), self.settings.clone())?;
        Ok(self.evaluate_with(&mut filter))
    }

    /// Runs the given filter (whose limits and settings the caller vouches for).
    pub fn evaluate_with(&self, filter: &mut SafetyFilter) -> FilterResponse {
        match &self.nominal {
            Nominal::Step(step) => FilterResponse::Tick(Box::new(filter.tick(&self.state, step))),
            Nominal::Chunk(poses) => {
                FilterResponse::Chunk(Box::new(filter.chunk(&self.state, poses)))
            }
        }
    }
}

/// Processes one input line: a request gives a decision, anything else an error record.
pub fn process_line(line_number: usize, line: &str) -> FilterResponse {
    let request: FilterRequest = match serde_json::from_str(line) {
        Ok(request) => request,
        Err(e) => {
            return FilterResponse::Error {
                line: line_number,
                error: format!("malformed request: {e}"),
            };
        }
    };
    match request.evaluate() {
        Ok(response) => response,
        Err(e) => FilterResponse::Error {
            line: line_number,
            error: e.to_string(),
        },
    }
}

/// JSON schemas of the request and the response, as one object.
pub fn schemas() -> Value {
    serde_json::json!({
        "request": schemars::schema_for!(FilterRequest),
        "response": schemars::schema_for!(FilterResponse),
    })
}

/// The part of a response that replay compares: everything but wall-clock measurements
/// (`solve_time_s`), which no two runs share.
pub fn replay_view(value: &Value) -> Value {
    match value {
        Value::Object(map) => Value::Object(
            map.iter()
                .filter(|(k, _)| k.as_str() != "solve_time_s")
                .map(|(k, v)| (k.clone(), replay_view(v)))
                .collect(),
        ),
        Value::Array(items) => Value::Array(items.iter().map(replay_view).collect()),
        other => other.clone(),
    }
}

/// A difference between a logged decision and its replay.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReplayMismatch {
    /// JSON pointer of the first differing value.
    pub pointer: String,
    /// Logged value.
    pub logged: Value,
    /// Recomputed value.
    pub replayed: Value,
}

/// Re-runs the filter on a logged request and compares the result with the logged response
/// (as JSON, so every float is compared by its exact shortest round-trip text, i.e. its bits).
pub fn replay(
    request: &FilterRequest,
    logged_response: &Value,
) -> Result<Option<ReplayMismatch>, LimitsError> {
    let replayed = serde_json::to_value(request.evaluate()?).unwrap_or(Value::Null);
    Ok(first_difference(
        &replay_view(logged_response),
        &replay_view(&replayed),
        String::new(),
    ))
}

fn first_difference(logged: &Value, replayed: &Value, pointer: String) -> Option<ReplayMismatch> {
    match (logged, replayed) {
        (Value::Object(a), Value::Object(b)) => {
            for key in a.keys().chain(b.keys().filter(|k| !a.contains_key(*k))) {
                let (x, y) = (
                    a.get(key).unwrap_or(&Value::Null),
                    b.get(key).unwrap_or(&Value::Null),
                );
                if let Some(diff) = first_difference(x, y, format!("{pointer}/{key}")) {
                    return Some(diff);
                }
            }
            None
        }
        (Value::Array(a), Value::Array(b)) if a.len() == b.len() => a
            .iter()
            .zip(b)
            .enumerate()
            .find_map(|(i, (x, y))| first_difference(x, y, format!("{pointer}/{i}"))),
        _ if logged == replayed => None,
        _ => Some(ReplayMismatch {
            pointer,
            logged: logged.clone(),
            replayed: replayed.clone(),
        }),
    }
}
