//! `usvla audit report`: one self-contained HTML page per session for the trial record, from
//! its audit log (and, for the task and the operator, the log's `session.toml` attachment,
//! which is why this lives in the supervisor and not in `audit-logs`).
//!
//! The page holds the pseudonymous subject and operator, the task, the UTC start, the state
//! timeline, success and timesteps, force, tilt and speed against their limits, the filter's
//! interventions and fallbacks by constraint, faults and operator actions, ultrasound frames at
//! contact, at the target view and at the end, and the verdict of `audit_logs::verify` with the
//! fingerprint of the key it checked. It needs no network to be viewed and prints to PDF.
//!
//! The report must never call a session verified unless `verify` did; a tampered or truncated
//! log still gets a page, whose banner says so first. It never writes over an existing file.

pub mod collect;
mod figures;
mod html;

use std::path::{Path, PathBuf};

use audit_logs::{AuditError, SessionSummary, VerifyOptions, VerifyReport};

/// A built report.
#[derive(Debug)]
pub struct AuditReport {
    /// The page.
    pub html: String,
    /// `verify`'s verdict, which the page shows.
    pub verify: VerifyReport,
    /// `summary`'s figures, which the page shows.
    pub summary: SessionSummary,
}

/// Why no report was made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The log could not be opened or read.
    #[error(transparent)]
    Audit(#[from] AuditError),
    /// A file could not be read or the report written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        error: std::io::Error,
    },
}

/// Builds the report of the session in `log`, verified with `options` (a pinned public key
/// proves who wrote it; without one, only that it is unchanged). `Err` only when the log
/// cannot be read at all: what is wrong inside it is the report's subject.
pub fn build(log: &Path, options: &VerifyOptions) -> Result<AuditReport, ReportError> {
    let verify = audit_logs::verify(log, options)?;
    let summary = audit_logs::summarise(log)?;
    let data = collect::collect(log, options.record_limit)?;
    let file_sha256 = crate::dataset::file_sha256(log).map_err(|error| ReportError::Io {
        path: log.to_path_buf(),
        error,
    })?;
    let file = log.file_name().map_or_else(
        || log.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let html = html::page(&html::PageInputs {
        file: &file,
        file_sha256: &file_sha256,
        verify: &verify,
        summary: &summary,
        data: &data,
    });
    Ok(AuditReport {
        html,
        verify,
        summary,
    })
}

/// Writes `html` to `out`, which must not exist; the file is its owner's alone (mode 0600: it
/// holds patient images).
pub fn write_new(out: &Path, html: &str) -> Result<(), ReportError> {
    use std::io::Write;
    let io = |error| ReportError::Io {
        path: out.to_path_buf(),
        error,
    };
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let mut file = options.open(out).map_err(io)?;
    file.write_all(html.as_bytes()).map_err(io)?;
    file.sync_all().map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;
    use audit_logs::records::{FaultRecord, LogLine, OperatorAction, Time, log_level};
    use audit_logs::synthetic::{self, Script};
    use audit_logs::{SessionInfo, SessionWriter, WriterOptions};

    const EVIL: &str = r#""><script>alert(1)</script><img src=x onerror=alert(2)>"#;

    /// A synthetic session whose every free text is markup.
    fn hostile_session(path: &Path) {
        let key = audit_logs::keys::random_signing_key().unwrap();
        let info = SessionInfo::new(format!("session{EVIL}"), format!("subject{EVIL}"));
        let w = SessionWriter::create(path, info, key, WriterOptions::default()).unwrap();
        synthetic::attach_standard(&w).unwrap();
        let script = Script::small(40);
        for tick in 0..script.ticks {
            synthetic::log_tick(&w, &script, tick).unwrap();
        }
        let t = synthetic::tick_time_ns(40);
        w.log_wait(OperatorAction {
            robot_time_ns: t,
            operator: format!("op{EVIL}"),
            action: "pause".into(),
            detail: EVIL.into(),
        })
        .unwrap();
        w.log_wait(FaultRecord {
            robot_time_ns: t,
            source: "driver".into(),
            code: format!("code{EVIL}"),
            message: format!("</table>{EVIL}"),
        })
        .unwrap();
        w.log_wait(LogLine {
            timestamp: Time::from_ns(t),
            level: log_level::ERROR,
            message: EVIL.into(),
            name: "supervisor".into(),
            file: String::new(),
            line: 0,
        })
        .unwrap();
        w.finish(&format!("end{EVIL}"), t).unwrap();
    }

    #[test]
    fn no_text_from_the_log_becomes_markup() {
        let dir = std::env::temp_dir().join(format!("usvla-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("hostile.mcap");
        hostile_session(&log);
        let report = build(&log, &VerifyOptions::default()).unwrap();
        assert_eq!(report.verify.status, audit_logs::VerifyStatus::Verified);
        let html = &report.html;
        for markup in ["<script", "<img src=x", "onerror=alert(2)>"] {
            assert!(!html.contains(markup), "{markup} in the page");
        }
        assert!(html.contains("subject&quot;&gt;&lt;script&gt;alert(1)&lt;/script&gt;"));
        assert!(
            html.contains("end&quot;&gt;&lt;script&gt;"),
            "the end reason, escaped"
        );
        // Every image is inline; nothing is fetched from anywhere.
        assert!(!html.contains("http://") && !html.contains("https://"));
        assert_eq!(
            html.matches("<img ").count(),
            html.matches(r#"src="data:image/png;base64,"#).count()
        );
        // The synthetic log's attachments are no session config or limits: said, not invented.
        assert!(html.contains("Operator</th><td>not recorded"), "operator");
        assert!(html.contains("No limit lines: limits.toml does not parse"));
        // The report never overwrites.
        let out = dir.join("report.html");
        write_new(&out, html).unwrap();
        assert!(matches!(
            write_new(&out, "other"),
            Err(ReportError::Io { .. })
        ));
        assert_eq!(&std::fs::read_to_string(&out).unwrap(), html);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
