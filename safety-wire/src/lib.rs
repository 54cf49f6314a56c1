//! The trusted core's outside formats, kept out of `safety-qp` so that the core reads no bytes:
//!
//! - the JSON-lines interface of `usvla safety filter` (one [`FilterRequest`] per line in, one
//!   [`FilterResponse`] per line out, a malformed line an error record) and the JSON schemas
//!   of `usvla safety schema`;
//! - the bit-for-bit replay comparison of a logged decision that audit replay uses;
//! - the limits' TOML file ([`limits_from_toml`]).
//!
//! This crate must never decide anything itself: every decision comes from
//! `safety_qp::SafetyFilter`, and every limit read here is validated by
//! `safety_qp::Limits::validate` before it is returned. Nothing here panics on outside input.

mod request;

pub use request::{
    FilterRequest, FilterResponse, Nominal, ReplayMismatch, process_line, replay, replay_view,
    schemas,
};

use safety_qp::{Limits, LimitsError};

/// Parses limits from TOML (unknown fields refused) and validates them; the first problem is
/// a one-line error naming its field (`<toml>` for a file that does not parse).
pub fn limits_from_toml(text: &str) -> Result<Limits, LimitsError> {
    let limits: Limits = toml::from_str(text).map_err(|e| LimitsError {
        field: "<toml>".into(),
        reason: e.message().replace('\n', " "),
    })?;
    limits.validate()?;
    Ok(limits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_round_trip_and_unknown_fields() {
        let limits = limits_from_toml("[force]\nhard_max_n = 18.0\n").unwrap();
        assert_eq!(limits.force.hard_max_n, 18.0);
        let error = limits_from_toml("[force]\nhard_max = 18.0\n").unwrap_err();
        assert_eq!(error.field, "<toml>");
        let text = toml::to_string(&limits).unwrap();
        assert_eq!(limits_from_toml(&text).unwrap(), limits);
    }

    #[test]
    fn limits_looser_than_the_default_are_refused_with_their_field() {
        let error = limits_from_toml("[force]\nhard_max_n = 30.0\n").unwrap_err();
        assert_eq!(error.field, "force.hard_max_n", "{error}");
    }
}
