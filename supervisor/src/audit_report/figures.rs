//! The report's figures, built from what was read of the log: the state timeline, contact
//! force, tilt and speed against their limits, and the filter's interventions by constraint.

use super::collect::SessionData;
use crate::plot::{Axis, Figure, LimitLine, PALETTE, Rgb, Series, Style};
use crate::state::SupervisorState;

const MEASURED: Rgb = PALETTE[0];
const BAND: Rgb = PALETTE[2];
const HARD: Rgb = PALETTE[3];
const REFLEX: Rgb = PALETTE[4];
const FALLBACK: Rgb = PALETTE[3];

fn time_axis() -> Axis {
    Axis::new("robot time since session start", "s")
}

/// The supervisor's state over time, as a step curve over the states visited (in the
/// session's order).
pub fn state_timeline(data: &SessionData, end_s: f64) -> Option<Figure> {
    let first = data.transitions.first()?;
    let mut names: Vec<String> = Vec::new();
    for name in std::iter::once(&first.from).chain(data.transitions.iter().map(|t| &t.to)) {
        if !names.contains(name) {
            names.push(name.clone());
        }
    }
    // In the session's order; states this build does not know go last.
    let rank = |name: &String| {
        SupervisorState::ALL
            .iter()
            .position(|s| s.name() == name)
            .unwrap_or(usize::MAX)
    };
    names.sort_by_key(rank);
    let y = |name: &str| names.iter().position(|n| n == name).unwrap_or(0) as f64;
    let mut points = vec![(0.0, y(&first.from))];
    let mut last = 0.0f64;
    for t in &data.transitions {
        let at = data.seconds(t.robot_time_ns);
        last = last.max(at);
        points.push((at, y(&t.to)));
    }
    let final_state = points.last().map_or(0.0, |p| p.1);
    points.push((end_s.max(last), final_state));
    Some(Figure {
        title: "Supervisor state".into(),
        x: time_axis(),
        y: Axis::categorical("state", names),
        series: vec![Series {
            name: "state".into(),
            colour: MEASURED,
            style: Style::Step,
            points,
        }],
        limits: Vec::new(),
    })
}

fn limit(name: String, value: f64, colour: Rgb) -> LimitLine {
    LimitLine {
        name,
        value,
        colour,
    }
}

/// Contact force along the probe axis against the scanning band, the hard limit and the
/// driver's reflex.
pub fn force(data: &SessionData) -> Figure {
    let limits = match &data.limits {
        Ok(l) => vec![
            limit(
                format!("scanning band low {} N", l.force.scan_min_n),
                l.force.scan_min_n,
                BAND,
            ),
            limit(
                format!("scanning band high {} N", l.force.scan_max_n),
                l.force.scan_max_n,
                BAND,
            ),
            limit(
                format!("hard limit {} N", l.force.hard_max_n),
                l.force.hard_max_n,
                HARD,
            ),
            limit(
                format!("driver reflex {} N", l.force.reflex_n),
                l.force.reflex_n,
                REFLEX,
            ),
        ],
        Err(_) => Vec::new(),
    };
    Figure {
        title: "Contact force".into(),
        x: time_axis(),
        y: Axis::new("force along the probe axis", "N"),
        series: vec![measured_line(
            "measured, each tick",
            data.ticks.iter().map(|t| (t.t_s, t.force_n)).collect(),
        )],
        limits,
    }
}

/// Probe tilt from the estimated skin normal against the tilt limit.
pub fn tilt(data: &SessionData) -> Figure {
    let limits = match &data.limits {
        Ok(l) => vec![limit(
            format!("tilt limit {}°", l.orientation.tilt_max_deg),
            l.orientation.tilt_max_deg,
            HARD,
        )],
        Err(_) => Vec::new(),
    };
    Figure {
        title: "Probe tilt".into(),
        x: time_axis(),
        y: Axis::new("tilt from the estimated skin normal", "°"),
        series: vec![measured_line(
            "measured, each tick",
            data.ticks.iter().map(|t| (t.t_s, t.tilt_deg)).collect(),
        )],
        limits,
    }
}

/// Measured TCP speed against the free-space and near-skin speed limits.
pub fn speed(data: &SessionData) -> Figure {
    let limits = match &data.limits {
        Ok(l) => vec![
            limit(
                format!("free-space limit {} mm/s", l.speed.free_m_s * 1e3),
                l.speed.free_m_s * 1e3,
                HARD,
            ),
            limit(
                format!("near-skin limit {} mm/s", l.speed.near_m_s * 1e3),
                l.speed.near_m_s * 1e3,
                REFLEX,
            ),
        ],
        Err(_) => Vec::new(),
    };
    Figure {
        title: "TCP speed".into(),
        x: time_axis(),
        y: Axis::new("speed", "mm/s"),
        series: vec![measured_line(
            "measured, per tick period",
            data.speed_mm_s.clone(),
        )],
        limits,
    }
}

/// When each constraint changed the nominal step and when a fallback went out instead.
pub fn interventions(data: &SessionData) -> Option<Figure> {
    let mut names: Vec<String> = data
        .ticks
        .iter()
        .flat_map(|t| {
            let fallback = t.fallback.iter().map(|f| format!("fallback: {f}"));
            t.interventions.iter().cloned().chain(fallback)
        })
        .collect();
    names.sort();
    names.dedup();
    if names.is_empty() {
        return None;
    }
    let y = |name: &str| names.iter().position(|n| n == name).unwrap_or(0) as f64;
    let changed = data
        .ticks
        .iter()
        .flat_map(|t| t.interventions.iter().map(|c| (t.t_s, y(c))))
        .collect();
    let fallbacks = data
        .ticks
        .iter()
        .filter_map(|t| Some((t.t_s, y(&format!("fallback: {}", t.fallback.as_ref()?)))))
        .collect();
    let height = names.len();
    Some(Figure {
        title: format!("Safety filter interventions by constraint ({height} kinds)"),
        x: time_axis(),
        y: Axis::categorical("constraint", names),
        series: vec![
            Series {
                name: "changed the nominal step".into(),
                colour: MEASURED,
                style: Style::Points,
                points: changed,
            },
            Series {
                name: "fallback sent".into(),
                colour: FALLBACK,
                style: Style::Points,
                points: fallbacks,
            },
        ],
        limits: Vec::new(),
    })
}

/// The measured quantity as a line.
fn measured_line(name: &str, points: Vec<(f64, f64)>) -> Series {
    Series {
        name: name.into(),
        colour: MEASURED,
        style: Style::Line,
        points,
    }
}
