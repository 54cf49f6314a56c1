//! `usvla safety filter` and `usvla safety schema` as a user runs them.

use std::io::Write;
use std::process::{Command, Stdio};

const STATE: &str = r#"{"tick":3,"tick_period_s":0.0666666,"commanded_pose":{"position_m":[0.0,0.0,0.4],"rotation_vector_rad":[3.14159,0.0,0.0]},"measured_pose":{"position_m":[0.0,0.0,0.4],"rotation_vector_rad":[3.14159,0.0,0.0]},"measured_wrench":{"force_n":[0.0,0.0,0.0],"torque_n_m":[0.0,0.0,0.0]},"measurement_age_s":0.002,"joints":{"positions_rad":[0,0,1.5708,0,1.5708,0],"jacobian":[[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]],"lower_rad":[-3,-3,-3,-3,-3,-3],"upper_rad":[3,3,3,3,3,3]},"normal_bound":"exact"}"#;

fn usvla(args: &[&str], stdin: &str) -> (i32, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

#[test]
fn filter_answers_every_line_and_flags_bad_ones() {
    let step =
        format!(r#"{{"state":{STATE},"limits":{{}},"nominal":{{"step":[0.01,0,0,0,0,0]}}}}"#);
    let chunk = format!(
        r#"{{"state":{STATE},"nominal":{{"chunk":[{{"position_m":[0.0005,0,0.4],"rotation_vector_rad":[3.14159,0,0]}}]}}}}"#
    );
    let loose = format!(
        r#"{{"state":{STATE},"limits":{{"force":{{"hard_max_n":40.0}}}},"nominal":{{"step":[0,0,0,0,0,0]}}}}"#
    );
    let input = format!("{step}\nnot json\n\n{chunk}\n{loose}\n");
    let (code, stdout, _) = usvla(&["safety", "filter"], &input);
    assert_eq!(code, 1, "a bad line makes the exit code non-zero");
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    let tick = &lines[0]["tick"];
    assert!(tick["outcome"]["command"].is_object());
    let dp = tick["filtered"]["dp_m"][0].as_f64().unwrap();
    assert!(
        dp > 0.0 && dp < 0.0034,
        "speed- and acceleration-limited: {dp}"
    );
    assert_eq!(lines[1]["error"]["line"], 2);
    assert!(
        lines[1]["error"]["error"]
            .as_str()
            .unwrap()
            .starts_with("malformed request")
    );
    assert_eq!(lines[2]["chunk"]["solver"]["status"], "nominal_feasible");
    assert!(
        lines[3]["error"]["error"]
            .as_str()
            .unwrap()
            .contains("force.hard_max_n")
    );
}

#[test]
fn good_input_exits_zero_and_schema_prints_both_schemas() {
    let step = format!(r#"{{"state":{STATE},"nominal":{{"step":[]}}}}"#);
    let (code, stdout, _) = usvla(&["safety", "filter"], &format!("{step}\n"));
    assert_eq!(code, 0);
    let decision: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert!(
        decision["tick"]["nominal_rejected"]
            .as_str()
            .unwrap()
            .contains("expected 6 values")
    );
    assert_eq!(decision["tick"]["fallback"]["used"], "hold");
    let (code, stdout, _) = usvla(&["safety", "schema"], "");
    assert_eq!(code, 0);
    let schema: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(schema["request"].is_object() && schema["response"].is_object());
}
