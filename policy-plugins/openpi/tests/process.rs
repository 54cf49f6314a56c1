//! Process plugins: spawn, health wait, output capture, crash and hang handling.

use std::time::{Duration, Instant};

use openpi_wire::{ProcessError, ProcessPlugin};
use policy_api::{Observation, PluginManifest, Policy, PolicyError};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn manifest(
    command: &[&str],
    port: u16,
    startup_timeout_s: f64,
    deadline_ms: u64,
) -> PluginManifest {
    let command: Vec<String> = command.iter().map(|s| format!("{s:?}")).collect();
    let text = format!(
        "name = \"echo\"\nkind = \"process\"\nendpoint = \"ws://127.0.0.1:{port}\"\ncommand = [{}]\n\
         chunk_length = 50\ndeadline_ms = {deadline_ms}\nstartup_timeout_s = {startup_timeout_s}\n\
         action = {{ space = \"absolute_tcp_pose\", rotation = \"roll_pitch_yaw\" }}\n",
        command.join(", ")
    );
    PluginManifest::from_toml(&text).unwrap()
}

fn echo(port: u16, extra: &[&str]) -> Vec<String> {
    let mut c = vec![
        env!("CARGO_BIN_EXE_openpi-echo-server").to_string(),
        "--port".into(),
        port.to_string(),
    ];
    c.extend(extra.iter().map(|s| s.to_string()));
    c
}

fn observation() -> Observation {
    Observation {
        tick: 1,
        robot_time_s: 0.0,
        prompt: "scan".into(),
        state: vec![0.4, 0.0, 0.2, 3.1, 0.0, 0.0],
        side_camera: None,
        wrist_camera: None,
        ultrasound: None,
        wrench: [0.0; 6],
    }
}

fn alive(pid: u32) -> bool {
    std::path::Path::new(&format!("/proc/{pid}")).exists()
        && !std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .unwrap_or_default()
            .contains(") Z ")
}

#[test]
fn a_healthy_plugin_serves_logs_and_stops() {
    let port = free_port();
    let command = echo(port, &[]);
    let refs: Vec<&str> = command.iter().map(String::as_str).collect();
    let mut plugin = ProcessPlugin::spawn(&manifest(&refs, port, 20.0, 2000)).unwrap();
    let pid = plugin.pid();
    assert!(alive(pid));
    let chunk = plugin.infer(&observation()).unwrap();
    assert_eq!((chunk.actions.len(), chunk.actions[0].len()), (50, 6));
    let (lines, _) = plugin.take_output();
    assert!(
        lines.iter().any(|l| l.text.contains("listening")),
        "{lines:?}"
    );
    let status = plugin.stop(Duration::from_secs(2));
    assert!(status.is_some());
    drop(plugin);
    assert!(!alive(pid));
}

#[test]
fn a_plugin_that_exits_at_start_up_is_a_clean_error() {
    let port = free_port();
    let start = Instant::now();
    let err = ProcessPlugin::spawn(&manifest(
        &["sh", "-c", "echo boom >&2; exit 3"],
        port,
        20.0,
        1000,
    ))
    .err()
    .unwrap();
    assert!(
        matches!(&err, ProcessError::ExitedDuringStartup { last_output, .. } if last_output.contains("boom")),
        "{err}"
    );
    assert!(start.elapsed() < Duration::from_secs(5));
    let err = ProcessPlugin::spawn(&manifest(&["/nonexistent/policy-server"], port, 20.0, 1000))
        .err()
        .unwrap();
    assert!(matches!(err, ProcessError::Spawn { .. }), "{err}");
}

#[test]
fn a_plugin_that_never_gets_healthy_is_stopped_after_the_timeout() {
    let port = free_port();
    let start = Instant::now();
    let err = ProcessPlugin::spawn(&manifest(&["sleep", "30"], port, 1.0, 1000))
        .err()
        .unwrap();
    assert!(matches!(err, ProcessError::NotHealthy { .. }), "{err}");
    assert!(
        start.elapsed() < Duration::from_secs(6),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn a_crash_mid_session_is_reported_as_an_exit() {
    let port = free_port();
    let command = echo(port, &["--exit-after", "1"]);
    let refs: Vec<&str> = command.iter().map(String::as_str).collect();
    let mut plugin = ProcessPlugin::spawn(&manifest(&refs, port, 20.0, 2000)).unwrap();
    plugin.infer(&observation()).unwrap();
    let err = plugin.infer(&observation()).unwrap_err();
    let PolicyError::Failed(message) = &err else {
        panic!("{err}")
    };
    assert!(message.contains("exited"), "{message}");
    // Later calls fail at once.
    let start = Instant::now();
    assert!(plugin.infer(&observation()).is_err());
    assert!(start.elapsed() < Duration::from_millis(500));
}

#[test]
fn a_hang_mid_session_is_a_deadline_error_not_a_hang() {
    let port = free_port();
    let command = echo(port, &["--hang-after", "1"]);
    let refs: Vec<&str> = command.iter().map(String::as_str).collect();
    let mut plugin = ProcessPlugin::spawn(&manifest(&refs, port, 20.0, 300)).unwrap();
    plugin.infer(&observation()).unwrap();
    let start = Instant::now();
    assert_eq!(
        plugin.infer(&observation()),
        Err(PolicyError::Deadline { deadline_ms: 300 })
    );
    assert!(
        start.elapsed() < Duration::from_secs(2),
        "{:?}",
        start.elapsed()
    );
    let pid = plugin.pid();
    drop(plugin);
    assert!(!alive(pid), "dropping the plugin must stop a hung child");
}

#[test]
fn every_line_a_plugin_prints_is_drained_in_order_and_numbered() {
    let port = free_port();
    let server = echo(port, &[]).join(" ");
    let script = format!(
        "i=0; while [ $i -lt 1500 ]; do echo \"out $i\"; i=$((i+1)); done; \
         echo 'warming up' >&2; exec {server}"
    );
    let plugin = ProcessPlugin::spawn(&manifest(&["sh", "-c", &script], port, 20.0, 2000)).unwrap();
    let mut policy: Box<dyn Policy> = Box::new(plugin);
    let mut lines = Vec::new();
    let until = Instant::now() + Duration::from_secs(20);
    while !lines
        .iter()
        .any(|l: &policy_api::PluginOutputLine| l.text.contains("listening"))
    {
        assert!(Instant::now() < until, "no `listening` line: {lines:?}");
        lines.extend(policy.drain_output());
        std::thread::sleep(Duration::from_millis(20));
    }
    // The numbering accounts for every line: contiguous, nothing dropped (1500 < the buffer).
    for (i, l) in lines.iter().enumerate() {
        assert_eq!((l.seq, l.dropped_before), (i as u64, 0), "{l:?}");
    }
    let out: Vec<&str> = lines
        .iter()
        .filter(|l| l.stream == policy_api::OutputStream::Stdout && l.text.starts_with("out "))
        .map(|l| l.text.as_str())
        .collect();
    assert_eq!(out.len(), 1500);
    assert!(
        out.iter()
            .enumerate()
            .all(|(i, t)| *t == format!("out {i}"))
    );
    assert!(
        lines
            .iter()
            .any(|l| l.stream == policy_api::OutputStream::Stderr && l.text == "warming up"),
        "{lines:?}"
    );
    // Drained lines are gone; a policy without a process prints nothing.
    policy.infer(&observation()).unwrap();
    assert!(
        policy
            .drain_output()
            .iter()
            .all(|l| l.seq >= lines.len() as u64)
    );
    let mut hold = quiet_policy();
    assert!(hold.drain_output().is_empty());
}

/// An in-process policy that prints nothing (the trait default).
fn quiet_policy() -> impl Policy {
    struct Quiet;
    impl Policy for Quiet {
        fn info(&self) -> policy_api::PolicyInfo {
            unreachable!("not called")
        }
        fn reset(&mut self) -> Result<(), PolicyError> {
            Ok(())
        }
        fn infer(&mut self, _: &Observation) -> Result<policy_api::ActionChunk, PolicyError> {
            Err(PolicyError::Failed("quiet".into()))
        }
    }
    Quiet
}
