//! The clinic's network path against the twin: the arm over RTDE and every image over
//! OpenIGTLink from [`TwinFrames`] (what `usvla twin serve --igtl` runs), with the limits
//! measured in the twin's world; and the documented response when the ultrasound stream stops
//! mid-scan while its connection stays up.
//!
//! | fault | response |
//! |---|---|
//! | the ultrasound stream stops at contact, keep-alives continue | sensor fault `sensor/frames` (stale frame, 0.2 s): arm stopped, safe stop, retract after the acknowledgement |
//!
//! Real-time sessions, one at a time.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use openigtlink::receiver::{Receiver, ReceiverConfig};
use openigtlink::server::FrameServer;
use supervisor::config::{SessionConfig, StreamRole};
use supervisor::twin_frames::{PoseSource, TwinFrames, device};
use system_tests::{
    FORCE_TOLERANCE_N, Monitored, assert_faulted_then_done, codes, run_monitored_against, scratch,
};
use ur7e_twin::{Clock, Twin, TwinConfig};

static REAL_TIME: Mutex<()> = Mutex::new(());

/// The shipped `configs/twin-igtl.toml`, logging under `dir`.
fn igtl_config(dir: &std::path::Path) -> SessionConfig {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/twin-igtl.toml");
    let mut config = SessionConfig::from_file(&path).expect("the shipped config parses");
    config.audit.dir = dir.to_path_buf();
    config.audit.images = false;
    config.operator.auto_acknowledge_s = Some(0.5);
    config
}

/// A real-time twin holding the session's patient, with the arm at the session's ready pose,
/// and its frames served over OpenIGTLink on a free port.
fn twin_with_frames(config: &SessionConfig) -> (Arc<Twin>, TwinFrames) {
    let tool = hw_ur7e::ProbeTool::default();
    let scene = supervisor::scene::Scene::from_config(config, &tool).unwrap();
    let twin_config = TwinConfig {
        initial_q_rad: scene.ready_q_rad,
        tool,
        ..TwinConfig::ephemeral(Clock::RealTime)
    };
    let twin = Arc::new(Twin::start(twin_config, Box::new(scene.patient.clone())).unwrap());
    let pose_twin = twin.clone();
    let pose: PoseSource = Arc::new(move || {
        let s = pose_twin.snapshot();
        (s.tcp_pose, s.time_s)
    });
    let frames = TwinFrames::start("127.0.0.1:0", scene.patient, pose, 15.0).unwrap();
    (twin, frames)
}

/// Points the session at `twin`'s ports, its pushed streams at `images` and its depth
/// streams at `depth`.
fn connect(config: &mut SessionConfig, twin: &Twin, images: &str, depth: &str) {
    config.robot.rtde_port = twin.rtde_addr().port();
    config.robot.secondary_port = twin.secondary_addr().port();
    config.robot.dashboard_port = twin.dashboard_addr().port();
    for role in StreamRole::ALL {
        let stream = config
            .sensors
            .stream_slot(role)
            .as_mut()
            .expect("every stream is configured");
        stream.address = if role.is_depth() { depth } else { images }.to_string();
    }
}

/// Limits of DESIGN.md section 4 as measured in the twin (tolerances in `system_tests`).
fn assert_within_limits(run: &Monitored) {
    let w = &run.world;
    let limits = safety_qp::Limits::default();
    assert!(
        w.samples > 1000,
        "the monitor sampled the twin {} times",
        w.samples
    );
    assert!(
        w.force_n <= limits.force.hard_max_n + FORCE_TOLERANCE_N,
        "true normal force {} N",
        w.force_n
    );
    assert!(
        w.outside_workspace_m <= 1e-3,
        "{} m outside the workspace",
        w.outside_workspace_m
    );
}

#[test]
fn a_scan_with_every_image_over_openigtlink_reaches_the_view_within_the_limits() {
    let _one = REAL_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let dir = scratch("igtl-scan");
    let mut config = igtl_config(&dir);
    let (twin, frames) = twin_with_frames(&config);
    let address = frames.local_addr().to_string();
    connect(&mut config, &twin, &address, &address);
    let run = run_monitored_against(config, &twin).unwrap();
    let r = &run.report;
    assert!(codes(&run).is_empty(), "{:?}", codes(&run));
    assert_eq!(
        r.success,
        Some(true),
        "the scan did not reach the view: {r:?}"
    );
    assert!(r.max_measured_force_n > 1.0, "no contact: {r:?}");
    assert_within_limits(&run);
    // Every image went over the link: three pushed streams for the whole session.
    let stats = frames.stats();
    assert!(stats.sent > 3 * 15 * 5, "{stats:?}");
    drop(frames);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_ultrasound_stream_that_stops_at_contact_is_a_sensor_fault_and_the_arm_retracts() {
    let _one = REAL_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let dir = scratch("igtl-us-stops");
    let mut config = igtl_config(&dir);
    let (twin, frames) = twin_with_frames(&config);
    // A relay between the twin's frames and the session, as a frame grabber between scanner
    // and PLUS: it forwards every pushed frame until the probe touches the skin, then stops
    // forwarding the ultrasound while the connection, the cameras and the keep-alives go on.
    let upstream = Receiver::start(ReceiverConfig::new(&frames.local_addr().to_string())).unwrap();
    let relay = FrameServer::bind("127.0.0.1:0", Arc::new(|_| Vec::new())).unwrap();
    let stop = AtomicBool::new(false);
    let cut = AtomicBool::new(false);
    connect(
        &mut config,
        &twin,
        &relay.local_addr().to_string(),
        &frames.local_addr().to_string(),
    );
    let run = std::thread::scope(|scope| {
        scope.spawn(|| {
            let mut last = [0u64; 3];
            let devices = [
                device::ULTRASOUND,
                device::SIDE_CAMERA,
                device::WRIST_CAMERA,
            ];
            while !stop.load(Ordering::Relaxed) {
                let s = twin.snapshot();
                let force = s.raw_wrench[..3].iter().map(|f| f * f).sum::<f64>().sqrt();
                if force > 1.0 {
                    cut.store(true, Ordering::Relaxed);
                }
                for (i, name) in devices.iter().enumerate() {
                    if *name == device::ULTRASOUND && cut.load(Ordering::Relaxed) {
                        continue;
                    }
                    if let Some(f) = upstream.latest("IMAGE", name)
                        && f.sequence > last[i]
                    {
                        last[i] = f.sequence;
                        relay.broadcast(f.message.clone());
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        let run = run_monitored_against(config, &twin);
        stop.store(true, Ordering::Relaxed);
        run
    })
    .unwrap();
    assert!(
        cut.load(Ordering::Relaxed),
        "the probe never touched the skin"
    );
    assert_faulted_then_done(&run, |c| c == "sensor/frames");
    let fault = run
        .report
        .faults
        .iter()
        .find(|f| f.code == "frames")
        .expect("the sensor fault");
    assert!(
        fault.message.contains("ultrasound") && fault.message.contains("stale"),
        "{fault:?}"
    );
    assert_within_limits(&run);
    std::fs::remove_dir_all(&dir).ok();
}
