//! The robot-state recorder thread: every state package to the audit log (and the live view),
//! then on to the tick loop.

use super::*;

/// Hands `entry` to the audit writer and, when `shown`, offers a copy to the live view. In
/// lock-step the robot clock waits for us, so waiting for room in the writer's queue costs
/// nothing; in real time a full queue is refused (an audit fault: the arm stops), never a stall.
pub(super) fn record(
    writer: &SessionWriter,
    live_view: Option<&LiveView>,
    lock_step: bool,
    entry: Entry,
    shown: bool,
) -> Result<(), audit_logs::LogError> {
    if shown {
        live_view::offer(live_view, &entry);
    }
    if lock_step {
        writer.log_wait(entry)
    } else {
        writer.log(entry)
    }
}

/// The live view shows every this-many-th robot state (50 Hz of the robot's 500 Hz: a smooth
/// plot without crowding the tick records out of its queue).
pub(super) const LIVE_VIEW_ROBOT_STATE_EVERY: u64 = 10;

/// The robot state recorder: logs every state package (blocking for room in lock-step, where
/// the robot clock waits; refusing when full in real time, which then stops the arm), offers
/// some to the live view, and passes each on to the tick loop.
pub(super) fn spawn_recorder(
    source: Receiver<RobotState>,
    writer: Arc<SessionWriter>,
    live_view: Option<Arc<LiveView>>,
    log_states: bool,
    lock_step: bool,
    failed: Arc<AtomicBool>,
) -> std::io::Result<(Receiver<RobotState>, std::thread::JoinHandle<()>)> {
    let (tx, rx) = std::sync::mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("robot-state-recorder".into())
        .spawn(move || {
            let mut received = 0u64;
            while let Ok(s) = source.recv() {
                received += 1;
                if log_states && !failed.load(Ordering::Relaxed) {
                    let state = Entry::from(RobotStateRecord {
                        robot_time_ns: robot_ns(s.timestamp_s),
                        q_rad: s.q,
                        qd_rad_s: s.qd,
                        tcp_pose: pose_to_ur(&s.tcp_pose),
                        tcp_wrench: s.tcp_force,
                        robot_mode: s.robot_mode,
                        safety_mode: s.safety_mode,
                    });
                    let shown = received.is_multiple_of(LIVE_VIEW_ROBOT_STATE_EVERY);
                    let logged = record(&writer, live_view.as_deref(), lock_step, state, shown);
                    if logged.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                }
                if tx.send(s).is_err() {
                    break;
                }
            }
        })?;
    Ok((rx, handle))
}
