//! Slow work off the tick thread: the chunk QP and the capture or rendering of the observation's
//! images (DESIGN.md section 3). An [`Offload`] runs one job at a time on its own named thread;
//! the tick loop hands it a job and, in real time, only ever polls for the answer, so a slow
//! job delays the plan, never a command. In lock-step the tick loop waits for the answer at once,
//! which keeps a run reproducible.

use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One finished job.
#[derive(Debug)]
pub struct Done<R> {
    /// What the job gave.
    pub result: R,
    /// Wall time the job took on its thread, s.
    pub wall_s: f64,
}

/// Why a job cannot be handed over or its answer taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum OffloadError {
    /// A job is already in flight.
    #[error("the {0} thread is busy with an earlier job")]
    Busy(&'static str),
    /// The thread is gone (its work panicked).
    #[error("the {0} thread has stopped")]
    Stopped(&'static str),
}

/// A worker thread for jobs of type `J` giving `R`.
pub struct Offload<J, R> {
    name: &'static str,
    jobs: Option<SyncSender<J>>,
    done: Receiver<Done<R>>,
    in_flight: bool,
    thread: Option<JoinHandle<()>>,
}

impl<J: Send + 'static, R: Send + 'static> Offload<J, R> {
    /// Starts the thread `name` running `work` on each job handed to it.
    pub fn spawn(
        name: &'static str,
        mut work: impl FnMut(J) -> R + Send + 'static,
    ) -> Result<Self, OffloadError> {
        let (job_tx, job_rx) = sync_channel::<J>(1);
        let (done_tx, done_rx) = sync_channel::<Done<R>>(1);
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                while let Ok(job) = job_rx.recv() {
                    let start = Instant::now();
                    let result = work(job);
                    let done = Done {
                        result,
                        wall_s: start.elapsed().as_secs_f64(),
                    };
                    if done_tx.send(done).is_err() {
                        break;
                    }
                }
            })
            .map_err(|_| OffloadError::Stopped(name))?;
        Ok(Self {
            name,
            jobs: Some(job_tx),
            done: done_rx,
            in_flight: false,
            thread: Some(thread),
        })
    }

    /// Whether a job is in flight.
    pub fn busy(&self) -> bool {
        self.in_flight
    }

    /// Hands `job` to the thread; refused while another is in flight.
    pub fn submit(&mut self, job: J) -> Result<(), OffloadError> {
        if self.in_flight {
            return Err(OffloadError::Busy(self.name));
        }
        let jobs = self.jobs.as_ref().ok_or(OffloadError::Stopped(self.name))?;
        jobs.try_send(job)
            .map_err(|_| OffloadError::Stopped(self.name))?;
        self.in_flight = true;
        Ok(())
    }

    /// The answer, if it has arrived (never blocks).
    pub fn try_take(&mut self) -> Result<Option<Done<R>>, OffloadError> {
        match self.done.try_recv() {
            Ok(done) => {
                self.in_flight = false;
                Ok(Some(done))
            }
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(OffloadError::Stopped(self.name)),
        }
    }

    /// The answer: waited for up to `wait` of wall time where given (lock-step), else taken
    /// only if it has arrived (real time).
    pub fn take(&mut self, wait: Option<Duration>) -> Result<Option<Done<R>>, OffloadError> {
        match wait {
            Some(timeout) => self.wait(timeout),
            None => self.try_take(),
        }
    }

    /// Waits up to `timeout` of wall time for the answer (lock-step).
    pub fn wait(&mut self, timeout: Duration) -> Result<Option<Done<R>>, OffloadError> {
        match self.done.recv_timeout(timeout) {
            Ok(done) => {
                self.in_flight = false;
                Ok(Some(done))
            }
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err(OffloadError::Stopped(self.name)),
        }
    }
}

impl<J, R> Drop for Offload<J, R> {
    fn drop(&mut self) {
        // Closing the job queue ends the thread after its current job; a job that hangs is
        // left behind rather than joined, so that it can never hang the supervisor.
        self.jobs.take();
        if let Some(thread) = self.thread.take()
            && thread.is_finished()
        {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slow_job_is_polled_for_without_waiting_and_one_runs_at_a_time() {
        let mut offload = Offload::spawn("test", |ms: u64| {
            std::thread::sleep(Duration::from_millis(ms));
            ms * 2
        })
        .unwrap();
        offload.submit(300).unwrap();
        let start = Instant::now();
        assert!(offload.try_take().unwrap().is_none());
        assert!(start.elapsed() < Duration::from_millis(100));
        assert_eq!(offload.submit(1), Err(OffloadError::Busy("test")));
        let done = offload.wait(Duration::from_secs(10)).unwrap().unwrap();
        assert_eq!(done.result, 600);
        assert!(done.wall_s >= 0.3);
        assert!(!offload.busy());
        offload.submit(1).unwrap();
        assert_eq!(
            offload
                .wait(Duration::from_secs(10))
                .unwrap()
                .unwrap()
                .result,
            2
        );
    }

    #[test]
    fn a_job_that_panics_stops_the_thread_and_says_so() {
        let mut offload = Offload::spawn("panics", |_: ()| -> u8 { panic!("job failed") }).unwrap();
        offload.submit(()).unwrap();
        assert_eq!(
            offload.wait(Duration::from_secs(10)).unwrap_err(),
            OffloadError::Stopped("panics")
        );
    }
}
