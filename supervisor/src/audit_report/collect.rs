//! Reading what the report shows from a session log, in one streaming pass: the time series
//! of the ticks and of the robot state, the state transitions, faults, operator actions and
//! log lines, the config and limits attachments, and the ultrasound frames at the key moments
//! (only those few frames are kept).

use std::ops::ControlFlow;
use std::path::Path;

use audit_logs::decode::{StoredRecord, read_records};
use audit_logs::records::{
    FaultRecord, LogLine, OperatorAction, SessionEnd, SessionStart, StateTransition, TickOutcome,
    TickRecord, log_level, topics,
};
use audit_logs::{AuditError, Entry};

use crate::config::SessionConfig;
use crate::plot;

/// Lists longer than this show their first entries only, with a count of the rest.
pub const LIST_CAP: usize = 200;

/// One tick as plotted.
#[derive(Clone, Debug, PartialEq)]
pub struct TickPoint {
    /// Robot time since the session start, s.
    pub t_s: f64,
    /// Supervisor state during the tick.
    pub state: String,
    /// Contact force along the probe axis, N.
    pub force_n: f64,
    /// Tilt from the estimated skin normal, degrees.
    pub tilt_deg: f64,
    /// Constraints that changed the nominal step.
    pub interventions: Vec<String>,
    /// The fallback sent instead of the command (`hold`, `retract`, `safe_stop`), if any.
    pub fallback: Option<String>,
}

/// The session's moments shown with an ultrasound frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Moment {
    /// First contact: the supervisor entered `contact`, or a tick measured at least the
    /// contact threshold, whichever came first.
    Contact,
    /// The view was reached (the scorer's success, else the first `hold`).
    Target,
    /// The last frame of the session.
    End,
}

impl Moment {
    /// Its caption.
    pub fn name(self) -> &'static str {
        match self {
            Moment::Contact => "contact",
            Moment::Target => "target view",
            Moment::End => "end",
        }
    }
}

/// An ultrasound frame chosen for a moment.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyFrame {
    /// Which moment.
    pub moment: Moment,
    /// When the moment was, s since the session start.
    pub moment_s: f64,
    /// When the frame was acquired, s since the session start.
    pub frame_s: f64,
    /// `image/png` or `image/jpeg`.
    pub media_type: &'static str,
    /// The encoded image.
    pub bytes: Vec<u8>,
    /// Size, px (0 where not known from a compressed image).
    pub width: u32,
    /// Height, px.
    pub height: u32,
}

/// What the session's `session.toml` attachment says, where it parses.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigFacts {
    /// Task number.
    pub task: u8,
    /// The instruction shown to the policy.
    pub instruction: String,
    /// `[operator] name`: the operator's role or pseudonym.
    pub operator: String,
    /// Whether the session had the simulation's ground truth (scored).
    pub scored: bool,
}

/// Everything the report shows that is read from the log.
#[derive(Debug)]
pub struct SessionData {
    /// Robot time the report counts from, ns: the session start's, else the first record's.
    pub start_ns: u64,
    /// The session start (record 0).
    pub start: Option<SessionStart>,
    /// From `session.toml`, or why not.
    pub config: Result<ConfigFacts, String>,
    /// From `limits.toml`, or why not.
    pub limits: Result<safety_qp::Limits, String>,
    /// Every tick.
    pub ticks: Vec<TickPoint>,
    /// Measured TCP speed over each tick period, (s since start, mm/s).
    pub speed_mm_s: Vec<(f64, f64)>,
    /// State transitions, in file order.
    pub transitions: Vec<StateTransition>,
    /// Operator actions (the first [`LIST_CAP`]).
    pub operator_actions: Vec<OperatorAction>,
    /// Faults (the first [`LIST_CAP`]).
    pub faults: Vec<FaultRecord>,
    /// Log lines at warning level or above (the first [`LIST_CAP`]).
    pub warnings: Vec<LogLine>,
    /// Entries left out of the three lists above: operator actions, faults, warnings.
    pub left_out: [u64; 3],
    /// The timesteps of the paper's protocol: the success tick's index among the 15 Hz scan
    /// ticks (as `usvla demo` and `usvla eval` count them), or all scan ticks without one.
    pub scan_ticks: u64,
    /// Robot time of the scorer's success, s since start.
    pub success_s: Option<f64>,
    /// The ultrasound frames at the key moments, in moment order.
    pub frames: Vec<KeyFrame>,
}

impl SessionData {
    /// Robot time `ns` in seconds since [`SessionData::start_ns`].
    pub fn seconds(&self, ns: u64) -> f64 {
        seconds_since(self.start_ns, ns)
    }
}

fn seconds_since(start_ns: u64, ns: u64) -> f64 {
    (ns as f64 - start_ns as f64) * 1e-9
}

/// A frame as read: its time and image, encoded for the page.
struct Frame {
    t_ns: u64,
    media_type: &'static str,
    bytes: Vec<u8>,
    width: u32,
    height: u32,
}

/// Picks, for each moment, the ultrasound frame nearest to it, keeping only the newest frame
/// and the chosen ones while the log streams past.
#[derive(Default)]
struct FramePicker {
    latest: Option<std::rc::Rc<Frame>>,
    pending: Vec<(Moment, u64)>,
    chosen: Vec<(Moment, u64, std::rc::Rc<Frame>)>,
}

impl FramePicker {
    fn moment(&mut self, moment: Moment, at_ns: u64) {
        let known = self.pending.iter().any(|(m, _)| *m == moment)
            || self.chosen.iter().any(|(m, _, _)| *m == moment);
        if !known {
            self.pending.push((moment, at_ns));
        }
    }

    fn frame(&mut self, frame: Frame) {
        let frame = std::rc::Rc::new(frame);
        let latest = self.latest.take();
        let mut still = Vec::new();
        for (moment, at) in std::mem::take(&mut self.pending) {
            if frame.t_ns < at {
                still.push((moment, at));
                continue;
            }
            let nearer = match &latest {
                Some(before) if at.abs_diff(before.t_ns) <= frame.t_ns - at => before.clone(),
                _ => frame.clone(),
            };
            self.chosen.push((moment, at, nearer));
        }
        self.pending = still;
        self.latest = Some(frame);
    }

    fn finish(mut self, end_ns: u64) -> Vec<(Moment, u64, std::rc::Rc<Frame>)> {
        if let Some(latest) = self.latest.clone() {
            for (moment, at) in std::mem::take(&mut self.pending) {
                self.chosen.push((moment, at, latest.clone()));
            }
            self.chosen
                .push((Moment::End, end_ns.max(latest.t_ns), latest));
        }
        self.chosen.sort_by_key(|(m, _, _)| *m as u8);
        self.chosen
    }
}

/// A logged image encoded for the page: raw `mono8`/`rgb8` as PNG, compressed PNG or JPEG as
/// it is; anything else (or inconsistent sizes) is left out.
fn encode_frame(entry: &Entry) -> Option<Frame> {
    match entry {
        Entry::Image { image, .. } => {
            let channels = match image.encoding.as_str() {
                "mono8" => 1,
                "rgb8" => 3,
                _ => return None,
            };
            let row = image.width as usize * channels;
            let rows = image.height as usize;
            let step = image.step as usize;
            if row == 0 || rows == 0 || step < row || image.data.len() < step * (rows - 1) + row {
                return None;
            }
            let pixels: Vec<u8> = (0..rows)
                .flat_map(|r| &image.data[r * step..r * step + row])
                .copied()
                .collect();
            let bytes = plot::encode_png(image.width, image.height, channels, &pixels).ok()?;
            Some(Frame {
                t_ns: image.timestamp.to_ns(),
                media_type: "image/png",
                bytes,
                width: image.width,
                height: image.height,
            })
        }
        Entry::CompressedImage { image, .. } => {
            let media_type = match image.format.as_str() {
                "png" => "image/png",
                "jpeg" | "jpg" => "image/jpeg",
                _ => return None,
            };
            Some(Frame {
                t_ns: image.timestamp.to_ns(),
                media_type,
                bytes: image.data.clone(),
                width: 0,
                height: 0,
            })
        }
        _ => None,
    }
}

/// Measured TCP speed from the robot state stream, averaged over windows of one tick period.
#[derive(Default)]
struct SpeedMeter {
    window_start: Option<(u64, [f64; 3])>,
    points: Vec<(u64, f64)>,
}

impl SpeedMeter {
    fn sample(&mut self, t_ns: u64, position: [f64; 3]) {
        if !position.iter().all(|v| v.is_finite()) {
            self.window_start = None;
            return;
        }
        let window_ns = (crate::TICK_S * 1e9) as u64;
        match self.window_start {
            Some((t0, p0)) if t_ns > t0 => {
                if t_ns - t0 >= window_ns {
                    let distance = (0..3).map(|i| (position[i] - p0[i]).powi(2)).sum::<f64>();
                    let speed = distance.sqrt() / ((t_ns - t0) as f64 * 1e-9);
                    self.points.push((t0 + (t_ns - t0) / 2, speed * 1e3));
                    self.window_start = Some((t_ns, position));
                }
            }
            // The first sample, or time went backwards: start a new window.
            _ => self.window_start = Some((t_ns, position)),
        }
    }
}

/// Pushes `item` unless `list` is full, counting what is left out.
fn capped<T>(list: &mut Vec<T>, left_out: &mut u64, item: T) {
    if list.len() < LIST_CAP {
        list.push(item);
    } else {
        *left_out += 1;
    }
}

fn config_facts(text: &str) -> Result<ConfigFacts, String> {
    let config = SessionConfig::from_toml(text, Path::new("."))
        .map_err(|e| format!("session.toml does not parse: {e}"))?;
    Ok(ConfigFacts {
        task: config.task.task,
        instruction: config.instruction(),
        operator: config.operator.name.clone(),
        scored: config.has_ground_truth(),
    })
}

/// Reads `path` front to back. `Err` only when the file cannot be opened or read.
pub fn collect(path: &Path, record_limit: usize) -> Result<SessionData, AuditError> {
    let mut start: Option<SessionStart> = None;
    let mut end: Option<SessionEnd> = None;
    let mut config = Err("no session.toml attachment in the log".to_string());
    let mut limits = Err("no limits.toml attachment in the log".to_string());
    let mut ticks_raw: Vec<(u64, TickRecord)> = Vec::new();
    let mut transitions = Vec::new();
    let mut operator_actions = Vec::new();
    let mut faults = Vec::new();
    let mut warnings = Vec::new();
    let mut left_out = [0u64; 3];
    let mut success_ns: Option<u64> = None;
    let mut speed = SpeedMeter::default();
    let mut picker = FramePicker::default();
    let mut first_ns: Option<u64> = None;
    let mut last_ns = 0u64;
    // The session's own threshold once its limits are read (attachments come first).
    let contact_threshold_n =
        std::cell::Cell::new(safety_qp::Limits::default().force.contact_threshold_n);
    read_records(
        path,
        record_limit,
        |visit| {
            let t = visit.at.header.log_time;
            first_ns.get_or_insert(t);
            last_ns = last_ns.max(t);
            match visit.record {
                Ok(StoredRecord::SessionStart(s)) => start = Some(*s),
                Ok(StoredRecord::SessionEnd(e)) => end = Some(e),
                Ok(StoredRecord::Entry(entry)) => match entry {
                    Entry::Tick(tick) => {
                        if tick.measured.force_n >= contact_threshold_n.get() {
                            picker.moment(Moment::Contact, tick.robot_time_ns);
                        }
                        ticks_raw.push((tick.robot_time_ns, strip(*tick)));
                    }
                    Entry::State(s) => {
                        match s.to.as_str() {
                            "contact" => picker.moment(Moment::Contact, s.robot_time_ns),
                            "hold" => picker.moment(Moment::Target, s.robot_time_ns),
                            _ => {}
                        }
                        transitions.push(s);
                    }
                    Entry::Operator(a) => {
                        if a.operator == crate::sensors::SCORER_OPERATOR
                            && a.action == "finish"
                            && success_ns.is_none()
                        {
                            success_ns = Some(a.robot_time_ns);
                            picker.moment(Moment::Target, a.robot_time_ns);
                        }
                        capped(&mut operator_actions, &mut left_out[0], a);
                    }
                    Entry::Fault(f) => capped(&mut faults, &mut left_out[1], f),
                    Entry::Log(line) if line.level >= log_level::WARNING => {
                        capped(&mut warnings, &mut left_out[2], line)
                    }
                    Entry::Robot(r) => {
                        let p = r.tcp_pose;
                        speed.sample(r.robot_time_ns, [p[0], p[1], p[2]]);
                    }
                    ref image @ (Entry::Image { ref topic, .. }
                    | Entry::CompressedImage { ref topic, .. })
                        if topic == topics::ULTRASOUND =>
                    {
                        if let Some(frame) = encode_frame(image) {
                            picker.frame(frame);
                        }
                    }
                    _ => {}
                },
                _ => {}
            }
            ControlFlow::Continue(())
        },
        |attachment| {
            let text = || String::from_utf8_lossy(attachment.data).into_owned();
            match attachment.name {
                "session.toml" => config = config_facts(&text()),
                "limits.toml" => {
                    limits = safety_wire::limits_from_toml(&text())
                        .map_err(|e| format!("limits.toml does not parse: {e}"));
                    if let Ok(l) = &limits {
                        contact_threshold_n.set(l.force.contact_threshold_n);
                    }
                }
                _ => {}
            }
            ControlFlow::Continue(())
        },
    )?;
    let start_ns = start
        .as_ref()
        .map(|s| s.robot_time_start_ns)
        .or(first_ns)
        .unwrap_or(0);
    let seconds = |ns: u64| seconds_since(start_ns, ns);
    // As the scorer counts them: the success tick's index among the scan ticks, from 0.
    let scan_ticks_until = |until: Option<u64>| {
        ticks_raw
            .iter()
            .filter(|(t, tick)| tick.supervisor_state == "scan" && until.is_none_or(|s| *t <= s))
            .count() as u64
    };
    let scan_ticks = match success_ns {
        Some(s) => scan_ticks_until(Some(s)).saturating_sub(1),
        None => scan_ticks_until(None),
    };
    let ticks = ticks_raw
        .into_iter()
        .map(|(t, tick)| TickPoint {
            t_s: seconds(t),
            force_n: tick.measured.force_n,
            tilt_deg: tick.measured.tilt_rad.to_degrees(),
            fallback: match tick.outcome {
                TickOutcome::Fallback { fallback, .. } => Some(fallback),
                TickOutcome::Command { .. } => None,
            },
            state: tick.supervisor_state,
            interventions: tick.interventions,
        })
        .collect();
    let end_ns = end.as_ref().map_or(last_ns, |e| e.robot_time_ns);
    let frames = picker
        .finish(end_ns)
        .into_iter()
        .map(|(moment, at, frame)| KeyFrame {
            moment,
            moment_s: seconds(at),
            frame_s: seconds(frame.t_ns),
            media_type: frame.media_type,
            bytes: frame.bytes.clone(),
            width: frame.width,
            height: frame.height,
        })
        .collect();
    Ok(SessionData {
        start_ns,
        start,
        config,
        limits,
        ticks,
        speed_mm_s: speed
            .points
            .into_iter()
            .map(|(t, v)| (seconds(t), v))
            .collect(),
        transitions,
        operator_actions,
        faults,
        warnings,
        left_out,
        scan_ticks,
        success_s: success_ns.map(seconds),
        frames,
    })
}

/// A tick record without its filter request and decision (large; the report does not show
/// them), so that a long session's ticks fit in memory.
fn strip(mut tick: TickRecord) -> TickRecord {
    tick.request = serde_json::Value::Null;
    tick.decision = serde_json::Value::Null;
    tick
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t_ns: u64) -> Frame {
        Frame {
            t_ns,
            media_type: "image/png",
            bytes: t_ns.to_le_bytes().to_vec(),
            width: 1,
            height: 1,
        }
    }

    #[test]
    fn each_moment_gets_the_frame_nearest_to_it_and_the_end_the_last() {
        let mut picker = FramePicker::default();
        picker.frame(frame(0));
        picker.frame(frame(10));
        // Logged after the frame that follows it: still the nearer of the two around it.
        picker.frame(frame(20));
        picker.moment(Moment::Contact, 12);
        picker.moment(Moment::Contact, 13); // the first one counts
        picker.frame(frame(30));
        picker.moment(Moment::Target, 29);
        picker.frame(frame(40));
        let chosen: Vec<(Moment, u64, u64)> = picker
            .finish(55)
            .into_iter()
            .map(|(m, at, f)| (m, at, f.t_ns))
            .collect();
        assert_eq!(
            chosen,
            [
                (Moment::Contact, 12, 20),
                (Moment::Target, 29, 30),
                (Moment::End, 55, 40)
            ]
        );
        // A moment after the last frame gets the last frame.
        let mut picker = FramePicker::default();
        picker.frame(frame(5));
        picker.moment(Moment::Target, 9);
        let chosen = picker.finish(9);
        assert_eq!(chosen[0].2.t_ns, 5);
        assert!(
            FramePicker::default().finish(1).is_empty(),
            "no frame, no figure"
        );
    }

    #[test]
    fn the_speed_is_the_distance_over_each_tick_period() {
        let mut meter = SpeedMeter::default();
        let period = (crate::TICK_S * 1e9) as u64;
        // 10 mm/s along x, sampled at 500 Hz for a second.
        for k in 0..=500u64 {
            let t = k * 2_000_000;
            meter.sample(t, [0.01 * t as f64 * 1e-9, 0.0, 0.0]);
        }
        assert!(meter.points.len() >= 14, "{}", meter.points.len());
        for &(t, v) in &meter.points {
            assert!((v - 10.0).abs() < 1e-6, "{v} mm/s at {t}");
        }
        assert!(meter.points[1].0 - meter.points[0].0 >= period);
        // A non-finite pose starts a new window rather than a jump.
        meter.sample(1_100_000_000, [f64::NAN, 0.0, 0.0]);
        meter.sample(1_200_000_000, [5.0, 0.0, 0.0]);
        assert!(meter.points.iter().all(|p| p.1 < 11.0));
    }

    #[test]
    fn raw_frames_with_inconsistent_sizes_are_left_out() {
        let image = |step: u32, len: usize| Entry::Image {
            topic: topics::ULTRASOUND.into(),
            image: audit_logs::records::RawImage {
                timestamp: audit_logs::records::Time::from_ns(1),
                frame_id: "ultrasound".into(),
                width: 4,
                height: 3,
                encoding: "mono8".into(),
                step,
                data: vec![7; len],
            },
        };
        assert!(encode_frame(&image(4, 12)).is_some());
        assert!(encode_frame(&image(6, 16)).is_some(), "padded rows");
        assert!(encode_frame(&image(4, 11)).is_none(), "too short");
        assert!(
            encode_frame(&image(3, 12)).is_none(),
            "step shorter than a row"
        );
    }
}
