//! Live view: a running session's records streamed to a Rerun viewer (`--rerun-connect ADDR`
//! of `usvla run` and `usvla demo`; cargo feature `rerun`).
//!
//! The tick loop and the robot-state recorder only clone an entry and offer it to a bounded
//! queue ([`LiveView::offer`]); a thread of this module turns entries into Rerun rows (the same
//! `audit_logs::rerun_export::RerunSink` that `usvla audit export` uses, so the live view and
//! the exported recording look alike) and the SDK's own threads send them. When the queue is
//! full the entry is left out of the *view* and counted; the audit log is written separately and
//! is always complete.
//!
//! This module must never block the tick loop, never wait on the network from it, and never
//! change what the audit log holds.

use audit_logs::Entry;
use serde::Serialize;

/// Entries that may wait for the live-view thread (about 4 s of ticks with their images).
pub const LIVE_VIEW_QUEUE: usize = 256;
/// Longest wait at the end of a session for the viewer to take what is still queued, s.
pub const LIVE_VIEW_FLUSH_TIMEOUT_S: f64 = 5.0;

/// Why the live view could not start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("live view: {0}")]
pub struct LiveViewError(pub String);

/// What the live view sent, for the session's report.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct LiveViewReport {
    /// Where it streamed to.
    pub address: String,
    /// Entries handed to the Rerun stream.
    pub entries_sent: u64,
    /// Entries left out of the view because its queue was full (never out of the audit log).
    pub entries_dropped: u64,
    /// Entries the Rerun sink refused.
    pub entries_failed: u64,
    /// The first error of the sink, if any (a failed entry or the final flush).
    pub first_error: Option<String>,
}

pub use imp::LiveView;

#[cfg(feature = "rerun")]
mod imp {
    use super::{LIVE_VIEW_FLUSH_TIMEOUT_S, LIVE_VIEW_QUEUE, LiveViewError, LiveViewReport};
    use audit_logs::Entry;
    use audit_logs::rerun_export::RerunSink;
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::mpsc::{Receiver, Sender, SyncSender, TrySendError, channel, sync_channel};
    use std::time::Duration;

    /// Time for the thread to drain its queue, on top of the flush timeout, s.
    const FINISH_MARGIN_S: f64 = 5.0;

    /// A session's live stream to a Rerun viewer (see the module doc).
    pub struct LiveView {
        address: String,
        queue: SyncSender<Entry>,
        dropped: AtomicU64,
        // Only `finish` reads it; the mutex makes the view shareable with the recorder thread.
        report: Mutex<Receiver<LiveViewReport>>,
    }

    impl LiveView {
        /// Streams to the viewer at `address` (`HOST:PORT` of its gRPC port, 9876 by default,
        /// or a `rerun+http://HOST:PORT/proxy` URL). Connecting happens in the background.
        pub fn connect(address: &str) -> Result<Self, LiveViewError> {
            let sink = RerunSink::connect(address).map_err(|e| LiveViewError(e.to_string()))?;
            Self::with_sink(address, sink)
        }

        /// Streams into a sink the caller built (a file or memory sink, for tests).
        pub fn with_sink(address: &str, sink: RerunSink) -> Result<Self, LiveViewError> {
            let (queue, entries) = sync_channel(LIVE_VIEW_QUEUE);
            let (report_tx, report) = channel();
            std::thread::Builder::new()
                .name("live-view".into())
                .spawn(move || forward(sink, entries, report_tx))
                .map_err(|e| LiveViewError(format!("cannot start its thread: {e}")))?;
            Ok(LiveView {
                address: address.to_string(),
                queue,
                dropped: AtomicU64::new(0),
                report: Mutex::new(report),
            })
        }

        /// Offers a copy of `entry` to the view; never waits (a full queue drops it from the
        /// view and counts it).
        pub fn offer(&self, entry: &Entry) {
            match self.queue.try_send(entry.clone()) {
                Ok(()) => {}
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }

        /// Ends the stream: what is queued is sent and the viewer gets about
        /// [`LIVE_VIEW_FLUSH_TIMEOUT_S`] to take it; a viewer that is slower than that does not
        /// hold up the end of the session (the thread is left to finish on its own).
        pub fn finish(self) -> LiveViewReport {
            let LiveView {
                address,
                queue,
                dropped,
                report,
            } = self;
            drop(queue);
            // The thread still turns what is queued into rows before its flush starts.
            let wait = Duration::from_secs_f64(LIVE_VIEW_FLUSH_TIMEOUT_S + FINISH_MARGIN_S);
            let received = match report.into_inner() {
                Ok(report) => report.recv_timeout(wait).ok(),
                Err(_) => None,
            };
            let mut report = received.unwrap_or_else(|| LiveViewReport {
                first_error: Some(format!(
                    "the live view did not finish within {} s",
                    wait.as_secs_f64()
                )),
                ..LiveViewReport::default()
            });
            report.address = address;
            report.entries_dropped += dropped.into_inner();
            report
        }
    }

    /// The live-view thread: entries into Rerun rows until the queue closes, then a bounded
    /// flush and the report (sent before the sink is dropped, which may wait on the network).
    fn forward(mut sink: RerunSink, entries: Receiver<Entry>, report: Sender<LiveViewReport>) {
        let mut out = LiveViewReport::default();
        for entry in entries {
            match sink.log_entry(&entry) {
                Ok(()) => out.entries_sent += 1,
                Err(e) => {
                    out.entries_failed += 1;
                    out.first_error.get_or_insert(e.to_string());
                }
            }
        }
        if let Err(e) = sink.flush_within(Duration::from_secs_f64(LIVE_VIEW_FLUSH_TIMEOUT_S)) {
            out.first_error.get_or_insert(e.to_string());
        }
        // The receiver may have given up waiting; then nobody needs the report.
        let _ = report.send(out);
    }
}

#[cfg(not(feature = "rerun"))]
mod imp {
    use super::{LiveViewError, LiveViewReport};
    use audit_logs::Entry;
    use std::convert::Infallible;

    /// A session's live stream to a Rerun viewer. This build lacks the `rerun` feature, so none
    /// can be made ([`LiveView::connect`] says how to get one).
    pub struct LiveView {
        never: Infallible,
    }

    impl LiveView {
        /// Refuses: this build has no Rerun SDK.
        pub fn connect(_address: &str) -> Result<Self, LiveViewError> {
            Err(LiveViewError(
                "--rerun-connect needs a build with the `rerun` feature: cargo build --release -p supervisor --features rerun"
                    .into(),
            ))
        }

        /// Cannot be called: no live view exists in this build.
        pub fn offer(&self, _entry: &Entry) {
            match self.never {}
        }

        /// Cannot be called: no live view exists in this build.
        pub fn finish(self) -> LiveViewReport {
            match self.never {}
        }
    }
}

/// Offers `entry` to the live view, if there is one.
pub fn offer(view: Option<&LiveView>, entry: &Entry) {
    if let Some(view) = view {
        view.offer(entry);
    }
}

/// Without the feature: the refusal. With it, `.ci/feature/rerun.sh` streams a whole demo
/// session to a Rerun server and checks what the server saved.
#[cfg(all(test, not(feature = "rerun")))]
mod tests {
    use super::*;

    #[test]
    fn without_the_feature_connect_says_how_to_get_one() {
        let Err(e) = LiveView::connect("127.0.0.1:9876") else {
            panic!("a build without the rerun feature made a live view");
        };
        let text = e.to_string();
        assert!(
            text.contains("--features rerun") && !text.contains('\n'),
            "{text}"
        );
    }
}
