//! The wire's parsers answer arbitrary bytes with a value or an error, never a panic: JSON
//! request lines and the limits' TOML.

use proptest::prelude::*;
use safety_wire::*;

/// A valid request line to mutate.
const VALID: &str = r#"{"state":{"tick":3,"tick_period_s":0.0666666,"commanded_pose":{"position_m":[0.0,0.0,0.4],"rotation_vector_rad":[3.14159,0.0,0.0]},"measured_pose":{"position_m":[0.0,0.0,0.4],"rotation_vector_rad":[3.14159,0.0,0.0]},"measured_wrench":{"force_n":[0.0,0.0,0.0],"torque_n_m":[0.0,0.0,0.0]},"measurement_age_s":0.002,"joints":{"positions_rad":[0,0,1.5708,0,1.5708,0],"jacobian":[[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]],"lower_rad":[-3,-3,-3,-3,-3,-3],"upper_rad":[3,3,3,3,3,3]},"surface":{"height_map":{"origin_m":[-1,-1],"spacing_m":0.5,"nx":5,"ny":5,"heights_m":[0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2,0.2]}}},"nominal":{"step":[0.001,0,0,0,0,0]}}"#;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 2_000,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

#[test]
fn the_valid_line_is_valid() {
    assert!(matches!(process_line(1, VALID), FilterResponse::Tick(_)));
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn request_lines_of_arbitrary_text_never_panic(line in ".{0,400}") {
        let response = process_line(1, &line);
        prop_assert!(matches!(response, FilterResponse::Error { .. }), "garbage must be an error record");
    }

    #[test]
    fn mutated_request_lines_never_panic(position in 0usize..VALID.len(), byte in any::<u8>(), cut in any::<bool>()) {
        let mut bytes = VALID.as_bytes().to_vec();
        if cut { bytes.truncate(position) } else { bytes[position] = byte }
        let line = String::from_utf8_lossy(&bytes);
        let _ = process_line(1, &line);
    }

    #[test]
    fn numbers_anywhere_in_a_request_never_panic(value in prop::num::f64::ANY, which in 0usize..40) {
        // Replace the which-th number in the line with an arbitrary (finite, JSON-printable) one.
        let printable = if value.is_finite() { value } else { 1e308 };
        let mut count = 0;
        let replaced: String = VALID
            .split(',')
            .map(|field| {
                let numeric = field.trim_matches(|c: char| !c.is_ascii_digit() && c != '.' && c != '-');
                if !numeric.is_empty() && numeric.parse::<f64>().is_ok() {
                    count += 1;
                    if count == which {
                        return field.replacen(numeric, &format!("{printable:e}"), 1);
                    }
                }
                field.to_string()
            })
            .collect::<Vec<_>>()
            .join(",");
        let _ = process_line(1, &replaced);
    }

    #[test]
    fn limits_toml_of_arbitrary_text_never_panics(text in ".{0,300}") {
        let _ = limits_from_toml(&text);
    }

}
