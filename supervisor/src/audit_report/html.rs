//! The report page: one HTML document with inline CSS, inline SVG figures and the ultrasound
//! frames as `data:` URIs, so it needs nothing outside itself to be viewed or printed.
//!
//! Every text that comes from the log goes through [`escape`]. The verification banner is the
//! first thing on the page and in its title, and only a `Verified` verdict of
//! `audit_logs::verify` makes it say verified.

use std::fmt::Write as _;

use audit_logs::{SessionSummary, VerifyReport, VerifyStatus};
use base64::Engine as _;

use super::collect::{KeyFrame, LIST_CAP, SessionData};
use super::figures;
use crate::plot::{Figure, escape};

/// What the page is made from.
pub struct PageInputs<'a> {
    /// The log's file name, as given.
    pub file: &'a str,
    /// SHA-256 (hex) of the log file.
    pub file_sha256: &'a str,
    /// `audit verify`'s verdict.
    pub verify: &'a VerifyReport,
    /// `audit summary`'s figures.
    pub summary: &'a SessionSummary,
    /// The series, events and frames.
    pub data: &'a SessionData,
}

const FIGURE_SIZE: (u32, u32) = (820, 300);

const CSS: &str = r#"
:root { --ink: #1a1a1a; --muted: #5a5a5a; --rule: #d0d0d0; }
* { box-sizing: border-box; }
body { font-family: Helvetica, Arial, sans-serif; color: var(--ink); margin: 0 auto; max-width: 880px; padding: 16px 24px 48px; font-size: 14px; line-height: 1.4; }
h1 { font-size: 22px; margin: 18px 0 4px; }
h2 { font-size: 17px; margin: 28px 0 8px; border-bottom: 1px solid var(--rule); padding-bottom: 3px; }
.mono, td.hash { font-family: "DejaVu Sans Mono", Menlo, Consolas, monospace; font-size: 12px; word-break: break-all; }
.lede, .note { color: var(--muted); }
.banner { padding: 14px 18px; border-radius: 6px; border: 3px solid; margin: 8px 0 12px; font-size: 15px; }
.banner strong { display: block; font-size: 24px; letter-spacing: 0.02em; }
.banner.verified { background: #e7f5e9; border-color: #2c8a3e; color: #13461e; }
.banner.incomplete { background: #fff4d6; border-color: #c98a00; color: #5a3d00; }
.banner.failed { background: #fde2e1; border-color: #c0211b; color: #6b0f0b; }
table { border-collapse: collapse; width: 100%; margin: 6px 0 10px; }
th, td { text-align: left; vertical-align: top; padding: 3px 8px 3px 0; border-bottom: 1px solid #eee; }
th { font-weight: 600; white-space: nowrap; }
table.facts th { width: 13em; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
figure { margin: 10px 0 16px; break-inside: avoid; page-break-inside: avoid; }
figure svg { max-width: 100%; height: auto; display: block; }
figcaption { color: var(--muted); font-size: 12px; margin-top: 2px; }
.frames { display: flex; flex-wrap: wrap; gap: 12px; }
.frames figure { flex: 1 1 240px; }
.frames img { width: 100%; image-rendering: pixelated; border: 1px solid var(--rule); background: black; }
@page { size: A4; margin: 14mm 12mm; }
@media print {
  body { max-width: none; padding: 0; font-size: 11px; }
  .banner, .banner * { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
  h2 { break-after: avoid; page-break-after: avoid; }
  table, tr, figure, .frames { break-inside: avoid; page-break-inside: avoid; }
  section { break-inside: auto; }
}
"#;

/// The banner's class, headline and detail for a verdict.
fn banner(verify: &VerifyReport) -> (&'static str, &'static str, String) {
    match verify.status {
        VerifyStatus::Verified => ("verified", "VERIFIED", verify.message.clone()),
        VerifyStatus::Incomplete => (
            "incomplete",
            "INCOMPLETE — NOT VERIFIED TO ITS END",
            format!(
                "{}. Everything below is read from the part of the file that is there.",
                verify.message
            ),
        ),
        VerifyStatus::Failed => (
            "failed",
            "NOT VERIFIED — TAMPERED OR CORRUPT",
            format!(
                "{} problem(s) found{}. Everything below is read from this file as it is and \
                 cannot be trusted.",
                verify.problems.len(),
                verify
                    .problems
                    .first()
                    .map_or(String::new(), |p| format!("; first: {}", p.detail))
            ),
        ),
    }
}

fn status_word(status: VerifyStatus) -> &'static str {
    match status {
        VerifyStatus::Verified => "verified",
        VerifyStatus::Incomplete => "incomplete",
        VerifyStatus::Failed => "failed",
    }
}

/// `value` with `decimals`, or "not recorded".
fn fixed(value: Option<f64>, decimals: usize) -> String {
    value.map_or("not recorded".into(), |v| format!("{v:.decimals$}"))
}

/// A row of the facts table; `value` is already HTML.
fn fact(out: &mut String, name: &str, value_html: &str) {
    let _ = write!(
        out,
        "<tr><th>{}</th><td>{value_html}</td></tr>",
        escape(name)
    );
}

/// A summary figure: its value carries `data-summary` (the key in `usvla audit summary`'s
/// JSON) and, where shown in other units, `data-scale`.
fn figure_row(
    out: &mut String,
    name: &str,
    key: &str,
    value: &str,
    unit: &str,
    scale: Option<f64>,
) {
    let scale = scale.map_or(String::new(), |s| format!(r#" data-scale="{s}""#));
    let _ = write!(
        out,
        r#"<tr><th>{}</th><td class="num"><span data-summary="{}"{scale}>{}</span> {}</td></tr>"#,
        escape(name),
        escape(key),
        escape(value),
        escape(unit)
    );
}

fn svg_figure(out: &mut String, figure: &Figure, caption: &str) {
    let _ = write!(
        out,
        "<figure>{}<figcaption>{}</figcaption></figure>",
        figure.to_svg(FIGURE_SIZE.0, FIGURE_SIZE.1),
        escape(caption)
    );
}

fn left_out(out: &mut String, count: u64, what: &str) {
    if count > 0 {
        let _ = write!(
            out,
            r#"<p class="note">{count} more {what} not shown (the first {LIST_CAP} are).</p>"#
        );
    }
}

/// The whole page.
pub fn page(inputs: &PageInputs<'_>) -> String {
    let PageInputs {
        verify,
        summary,
        data,
        ..
    } = inputs;
    let (class, headline, detail) = banner(verify);
    let session_id = summary
        .session_id
        .as_deref()
        .unwrap_or("(no session start)");
    let mut out = String::with_capacity(256 << 10);
    let _ = write!(
        out,
        r#"<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1"><title>{} — session report {}</title><style>{CSS}</style></head><body>"#,
        headline,
        escape(session_id)
    );
    let _ = write!(
        out,
        r#"<div class="banner {class}" id="verification" data-status="{}"><strong>{headline}</strong>{}</div>"#,
        status_word(verify.status),
        escape(&detail)
    );
    let _ = write!(
        out,
        r#"<h1>Session report <span class="mono">{}</span></h1><p class="lede">From <span class="mono">{}</span> (SHA-256 <span class="mono">{}</span>), written by usvla {}. Times are robot time since the session start unless marked UTC.</p>"#,
        escape(session_id),
        escape(inputs.file),
        escape(inputs.file_sha256),
        env!("CARGO_PKG_VERSION")
    );
    if let Some(problem) = &summary.read_problem {
        let _ = write!(
            out,
            r#"<p class="note"><strong>Read only in part:</strong> {}.</p>"#,
            escape(problem)
        );
    }
    session_section(&mut out, inputs);
    integrity_section(&mut out, verify);
    figures_section(&mut out, summary);
    timeline_section(&mut out, summary, data);
    limits_section(&mut out, data);
    filter_section(&mut out, summary, data);
    events_section(&mut out, data);
    frames_section(&mut out, &data.frames);
    attachments_section(&mut out, summary);
    out.push_str("</body></html>\n");
    out
}

fn session_section(out: &mut String, inputs: &PageInputs<'_>) {
    let (summary, data) = (inputs.summary, inputs.data);
    out.push_str(r#"<section id="session"><h2>Session</h2><table class="facts">"#);
    let not_recorded = || "not recorded".to_string();
    let text = |v: Option<&str>| escape(v.unwrap_or("not recorded"));
    fact(
        out,
        "Subject (pseudonym)",
        &text(summary.subject_pseudonym.as_deref()),
    );
    let config = data.config.as_ref();
    let mut operators: Vec<&str> = data
        .operator_actions
        .iter()
        .map(|a| a.operator.as_str())
        .collect();
    operators.sort_unstable();
    operators.dedup();
    let operator = match config {
        Ok(c) => format!(
            "{} <span class=\"note\">([operator] name in session.toml; actions logged by: {})</span>",
            escape(&c.operator),
            escape(&if operators.is_empty() {
                "none".into()
            } else {
                operators.join(", ")
            })
        ),
        Err(why) => format!("not recorded <span class=\"note\">({})</span>", escape(why)),
    };
    fact(out, "Operator", &operator);
    match config {
        Ok(c) => {
            fact(out, "Task", &format!("task {}", c.task));
            fact(out, "Instruction", &escape(&c.instruction));
        }
        Err(why) => fact(out, "Task", &format!("not recorded ({})", escape(why))),
    }
    let policy = summary.policy.as_ref().map_or_else(not_recorded, |p| {
        format!(
            "{} {}{}",
            p.name,
            p.version,
            p.weights_sha256
                .as_ref()
                .map_or(String::new(), |w| format!(", weights SHA-256 {w}"))
        )
    });
    fact(out, "Policy", &escape(&policy));
    fact(out, "UTC start", &text(summary.utc_start.as_deref()));
    fact(
        out,
        "UTC end",
        "not recorded (the log keeps robot time; each operator action's detail carries its UTC time)",
    );
    fact(
        out,
        "Duration (robot time)",
        &format!("{:.1} s", summary.duration_s),
    );
    fact(out, "End", &text(summary.end_reason.as_deref()));
    let (success, timesteps) = match (config.map(|c| c.scored), data.success_s) {
        (_, Some(at)) => (
            format!("yes, at {at:.1} s (the simulation's ground-truth scorer)"),
            format!("{} (15 Hz scan ticks to success)", data.scan_ticks),
        ),
        (Ok(true), None) => (
            "no (scored by the simulation's ground truth)".into(),
            format!("{} (15 Hz scan ticks run)", data.scan_ticks),
        ),
        _ => (
            "not scored (no ground truth outside simulation)".into(),
            format!("{} (15 Hz scan ticks run)", data.scan_ticks),
        ),
    };
    fact(out, "Success", &escape(&success));
    let _ = write!(
        out,
        r#"<tr><th>Timesteps</th><td><span data-report="timesteps">{}</span></td></tr>"#,
        escape(&timesteps)
    );
    if let Some(start) = &data.start {
        fact(
            out,
            "Software",
            &escape(&format!("{} ({})", start.software_version, start.build)),
        );
        fact(out, "Host", &escape(&start.host));
        fact(
            out,
            "Limits SHA-256",
            &format!(
                r#"<span class="mono">{}</span>"#,
                text(start.limits_sha256.as_deref())
            ),
        );
    }
    out.push_str("</table></section>");
}

fn integrity_section(out: &mut String, verify: &VerifyReport) {
    out.push_str(r#"<section id="integrity"><h2>Integrity: hash chain and signatures</h2><table class="facts">"#);
    let _ = write!(
        out,
        r#"<tr><th>Status</th><td><strong data-verify="status">{}</strong></td></tr>"#,
        status_word(verify.status)
    );
    let fingerprint = verify
        .public_key_fingerprint
        .as_deref()
        .unwrap_or("none (no session start read)");
    let _ = write!(
        out,
        r#"<tr><th>Public key fingerprint</th><td class="mono" data-verify="public_key_fingerprint">{}</td></tr>"#,
        escape(fingerprint)
    );
    let authorship = if verify.key_pinned {
        "pinned with --public-key: the signatures were checked against the site's key, which shows who wrote the log"
    } else {
        "the key written in the log itself (not pinned): this shows the log is unchanged since it was signed, not who signed it; pin the site's key with --public-key"
    };
    fact(out, "Key", &escape(authorship));
    let count = |n: u64| n.to_string();
    fact(
        out,
        "Records",
        &format!(
            "{} read, {} covered by a valid signature",
            count(verify.records),
            count(verify.signed_records)
        ),
    );
    fact(out, "Signed checkpoints", &count(verify.checkpoints));
    fact(
        out,
        "Signed session end",
        if verify.session_end {
            "yes, the last record"
        } else {
            "no"
        },
    );
    fact(
        out,
        "Truncated",
        if verify.truncated { "yes" } else { "no" },
    );
    fact(
        out,
        "Recovered copy",
        if verify.recovered.is_some() {
            "yes (usvla audit recover)"
        } else {
            "no"
        },
    );
    fact(
        out,
        "Records refused by the writer",
        &count(verify.rejected_records),
    );
    fact(out, "File size", &format!("{} bytes", verify.bytes));
    out.push_str("</table>");
    if !verify.problems.is_empty() {
        out.push_str("<table><tr><th>record</th><th>kind</th><th>problem</th></tr>");
        for p in &verify.problems {
            let _ = write!(
                out,
                "<tr><td class=\"num\">{}</td><td>{}</td><td>{}</td></tr>",
                p.record.map_or("-".into(), |r| r.to_string()),
                escape(&p.kind),
                escape(&p.detail)
            );
        }
        out.push_str("</table>");
    }
    out.push_str("</section>");
}

fn figures_section(out: &mut String, s: &SessionSummary) {
    out.push_str(r#"<section id="figures"><h2>Summary figures</h2><p class="note">As <span class="mono">usvla audit summary</span> reports them.</p><table class="facts">"#);
    let n = |v: u64| v.to_string();
    figure_row(
        out,
        "Duration (robot time)",
        "duration_s",
        &format!("{:.1}", s.duration_s),
        "s",
        None,
    );
    figure_row(out, "Records", "records", &n(s.records), "", None);
    figure_row(out, "Ticks", "ticks", &n(s.ticks), "", None);
    figure_row(out, "Chunks", "chunks", &n(s.chunks), "", None);
    figure_row(
        out,
        "Chunks rejected",
        "chunks_rejected",
        &n(s.chunks_rejected),
        "",
        None,
    );
    figure_row(
        out,
        "Ticks the filter changed",
        "interventions",
        &n(s.interventions),
        "",
        None,
    );
    figure_row(out, "Fallbacks", "fallbacks", &n(s.fallbacks), "", None);
    figure_row(
        out,
        "Verifier rejections",
        "verifier_rejections",
        &n(s.verifier_rejections),
        "",
        None,
    );
    figure_row(
        out,
        "Largest contact force",
        "max_force_n",
        &fixed(s.max_force_n, 2),
        "N",
        None,
    );
    figure_row(
        out,
        "Largest tilt",
        "max_tilt_deg",
        &fixed(s.max_tilt_deg, 1),
        "°",
        None,
    );
    figure_row(
        out,
        "Smallest surface distance",
        "min_surface_distance_m",
        &fixed(s.min_surface_distance_m.map(|m| m * 1e3), 2),
        "mm",
        Some(1e3),
    );
    figure_row(
        out,
        "State transitions",
        "state_transitions",
        &n(s.state_transitions),
        "",
        None,
    );
    figure_row(
        out,
        "Operator actions",
        "operator_actions",
        &n(s.operator_actions),
        "",
        None,
    );
    figure_row(out, "Faults", "faults", &n(s.faults.len() as u64), "", None);
    figure_row(
        out,
        "Checkpoints",
        "checkpoints",
        &n(s.checkpoints),
        "",
        None,
    );
    figure_row(
        out,
        "Records refused",
        "rejected_records",
        &n(s.rejected_records),
        "",
        None,
    );
    out.push_str("</table></section>");
}

/// A two-column table of per-name counts from the summary, keyed `key.name`.
fn counts_table(
    out: &mut String,
    heading: &str,
    key: &str,
    counts: &std::collections::BTreeMap<String, u64>,
) {
    let _ = write!(
        out,
        "<table><tr><th>{}</th><th>ticks</th></tr>",
        escape(heading)
    );
    if counts.is_empty() {
        out.push_str(r#"<tr><td colspan="2" class="note">none</td></tr>"#);
    }
    for (name, count) in counts {
        let _ = write!(
            out,
            r#"<tr><td>{}</td><td class="num"><span data-summary="{}.{}">{count}</span></td></tr>"#,
            escape(name),
            escape(key),
            escape(name)
        );
    }
    out.push_str("</table>");
}

fn timeline_section(out: &mut String, summary: &SessionSummary, data: &SessionData) {
    out.push_str(r#"<section id="timeline"><h2>State timeline</h2>"#);
    match figures::state_timeline(data, summary.duration_s.max(last_tick_s(data))) {
        Some(f) => svg_figure(
            out,
            &f,
            "The supervisor's state from its logged transitions.",
        ),
        None => out.push_str(r#"<p class="note">No state transition in the log.</p>"#),
    }
    out.push_str("<table><tr><th>time (s)</th><th>from</th><th>to</th><th>reason</th></tr>");
    for t in &data.transitions {
        let _ = write!(
            out,
            r#"<tr><td class="num">{:.2}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            data.seconds(t.robot_time_ns),
            escape(&t.from),
            escape(&t.to),
            escape(&t.reason)
        );
    }
    out.push_str("</table><table><tr><th>state</th><th>robot time (s)</th></tr>");
    for (state, seconds) in &summary.time_per_state_s {
        let _ = write!(
            out,
            r#"<tr><td>{}</td><td class="num"><span data-summary="time_per_state_s.{}">{seconds:.1}</span></td></tr>"#,
            escape(state),
            escape(state)
        );
    }
    out.push_str("</table></section>");
}

fn last_tick_s(data: &SessionData) -> f64 {
    data.ticks.last().map_or(0.0, |t| t.t_s)
}

fn limits_section(out: &mut String, data: &SessionData) {
    out.push_str(r#"<section id="limits"><h2>Force, tilt and speed against their limits</h2>"#);
    if let Err(why) = &data.limits {
        let _ = write!(
            out,
            r#"<p class="note">No limit lines: {}.</p>"#,
            escape(why)
        );
    }
    svg_figure(
        out,
        &figures::force(data),
        "Force along the probe axis at each tick's decision, from the F/T sensor.",
    );
    svg_figure(
        out,
        &figures::tilt(data),
        "Angle between the measured probe axis and the estimated skin normal at each tick; the filter holds the commanded axis within the limit less the normal's error bound.",
    );
    svg_figure(
        out,
        &figures::speed(data),
        "TCP speed from the logged robot state, over each tick period; the near-skin limit applies within 20 mm of the skin and in contact.",
    );
    out.push_str("</section>");
}

fn filter_section(out: &mut String, summary: &SessionSummary, data: &SessionData) {
    out.push_str(r#"<section id="filter"><h2>Safety filter: interventions and fallbacks</h2>"#);
    counts_table(
        out,
        "constraint that changed the step",
        "interventions_per_constraint",
        &summary.interventions_per_constraint,
    );
    counts_table(
        out,
        "fallback reason",
        "fallbacks_per_reason",
        &summary.fallbacks_per_reason,
    );
    match figures::interventions(data) {
        Some(f) => svg_figure(
            out,
            &f,
            "Each mark is one tick on which that constraint was active or a fallback went out.",
        ),
        None => {
            out.push_str(r#"<p class="note">The filter passed every nominal step unchanged.</p>"#)
        }
    }
    out.push_str("</section>");
}

fn events_section(out: &mut String, data: &SessionData) {
    out.push_str(r#"<section id="events"><h2>Faults, operator actions and warnings</h2>"#);
    let faults = data.faults.iter().map(|f| {
        let cells = [&f.source, &f.code, &f.message];
        (
            data.seconds(f.robot_time_ns),
            cells.map(|c| escape(c)).to_vec(),
        )
    });
    timed_table(out, "Faults", &["source", "code", "message"], faults);
    left_out(out, data.left_out[1], "faults");
    let actions = data.operator_actions.iter().map(|a| {
        let cells = [&a.operator, &a.action, &a.detail];
        (
            data.seconds(a.robot_time_ns),
            cells.map(|c| escape(c)).to_vec(),
        )
    });
    timed_table(
        out,
        "Operator actions",
        &["operator", "action", "detail"],
        actions,
    );
    left_out(out, data.left_out[0], "operator actions");
    let warnings = data.warnings.iter().map(|line| {
        let cells = [&line.name, &line.message];
        (
            data.seconds(line.timestamp.to_ns()),
            cells.map(|c| escape(c)).to_vec(),
        )
    });
    timed_table(
        out,
        "Log lines at warning level or above",
        &["from", "message"],
        warnings,
    );
    left_out(out, data.left_out[2], "log lines");
    out.push_str("</section>");
}

/// A headed table of events by robot time (the cells already escaped), or "None.".
fn timed_table(
    out: &mut String,
    heading: &str,
    columns: &[&str],
    rows: impl ExactSizeIterator<Item = (f64, Vec<String>)>,
) {
    let _ = write!(out, "<h3>{heading}</h3>");
    if rows.len() == 0 {
        out.push_str(r#"<p class="note">None.</p>"#);
        return;
    }
    out.push_str("<table><tr><th>time (s)</th>");
    for column in columns {
        let _ = write!(out, "<th>{column}</th>");
    }
    out.push_str("</tr>");
    for (time_s, cells) in rows {
        let _ = write!(out, r#"<tr><td class="num">{time_s:.2}</td>"#);
        for cell in cells {
            let _ = write!(out, "<td>{cell}</td>");
        }
        out.push_str("</tr>");
    }
    out.push_str("</table>");
}

fn frames_section(out: &mut String, frames: &[KeyFrame]) {
    out.push_str(r#"<section id="frames"><h2>Ultrasound at key moments</h2>"#);
    if frames.is_empty() {
        out.push_str(r#"<p class="note">No ultrasound frame in the log.</p></section>"#);
        return;
    }
    out.push_str(r#"<div class="frames">"#);
    // Moments that share a frame (frames are logged when the policy is asked) share a figure.
    let mut k = 0;
    while k < frames.len() {
        let f = &frames[k];
        let same = frames[k..]
            .iter()
            .take_while(|g| g.frame_s == f.frame_s && g.bytes == f.bytes)
            .count();
        let moments: Vec<String> = frames[k..k + same]
            .iter()
            .map(|g| {
                format!(
                    "<strong>{}</strong> at {:.2} s",
                    g.moment.name(),
                    g.moment_s
                )
            })
            .collect();
        let names: Vec<&str> = frames[k..k + same]
            .iter()
            .map(|g| g.moment.name())
            .collect();
        let size = if f.width > 0 {
            format!(", {} x {} px", f.width, f.height)
        } else {
            String::new()
        };
        let _ = write!(
            out,
            r#"<figure><img alt="ultrasound at {}" src="data:{};base64,{}"><figcaption>{}: the frame acquired at {:.2} s{size}</figcaption></figure>"#,
            names.join(" and "),
            f.media_type,
            base64::engine::general_purpose::STANDARD.encode(&f.bytes),
            moments.join(" and "),
            f.frame_s,
        );
        k += same;
    }
    out.push_str("</div></section>");
}

fn attachments_section(out: &mut String, summary: &SessionSummary) {
    out.push_str(r#"<section id="attachments"><h2>Attachments</h2><table><tr><th>name</th><th>media type</th><th>bytes</th><th>SHA-256</th></tr>"#);
    for a in &summary.attachments {
        let _ = write!(
            out,
            r#"<tr><td>{}</td><td>{}</td><td class="num">{}</td><td class="hash">{}</td></tr>"#,
            escape(&a.name),
            escape(&a.media_type),
            a.size_bytes,
            escape(&a.sha256)
        );
    }
    out.push_str("</table></section>");
}
