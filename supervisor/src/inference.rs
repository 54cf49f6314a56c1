//! The policy on its own thread: the tick loop hands it an observation and never waits for the
//! answer (DESIGN.md section 3), except in lock-step, where a chunk is due a fixed number of
//! ticks after its observation so that a run is reproducible.

use policy_api::{ActionChunk, Observation, PluginOutputLine, Policy, PolicyError, PolicyInfo};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One answer from the policy thread.
#[derive(Debug)]
pub struct InferenceReply {
    /// Tick of the observation it answers.
    pub observation_tick: u64,
    /// The chunk (absent for a reset) or the policy's error.
    pub result: Result<Option<ActionChunk>, PolicyError>,
    /// Wall time the policy took, s.
    pub wall_s: f64,
    /// What the plugin printed since the previous reply (process plugins), for the audit log.
    pub output: Vec<PluginOutputLine>,
}

enum Job {
    Infer(Box<Observation>),
    Reset,
}

/// A request in flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pending {
    /// Tick of the observation.
    pub observation_tick: u64,
    /// Robot time the request was made, s.
    pub robot_time_s: f64,
    /// Wall clock of the request.
    pub sent: Instant,
}

/// Why the policy thread cannot take or give an answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InferenceError {
    /// A request is already in flight.
    #[error("a request for tick {0} is already in flight")]
    Busy(u64),
    /// The policy thread is gone (the policy panicked or the plugin process died).
    #[error("the policy thread has stopped")]
    Stopped,
    /// The policy did not answer in time.
    #[error("the policy did not answer in time")]
    Timeout,
}

/// The policy thread.
pub struct InferenceWorker {
    info: PolicyInfo,
    requests: Option<SyncSender<Job>>,
    replies: Receiver<InferenceReply>,
    pending: Option<Pending>,
    pending_output: Vec<PluginOutputLine>,
    thread: Option<JoinHandle<()>>,
}

impl InferenceWorker {
    /// Moves `policy` onto its own thread.
    pub fn spawn(policy: Box<dyn Policy>) -> Result<Self, InferenceError> {
        let info = policy.info();
        let (request_tx, request_rx) = sync_channel::<Job>(1);
        let (reply_tx, reply_rx) = sync_channel::<InferenceReply>(1);
        let thread = std::thread::Builder::new()
            .name("policy".into())
            .spawn(move || {
                let mut policy = policy;
                while let Ok(job) = request_rx.recv() {
                    let start = Instant::now();
                    let (observation_tick, result) = match job {
                        Job::Infer(observation) => {
                            (observation.tick, policy.infer(&observation).map(Some))
                        }
                        Job::Reset => (u64::MAX, policy.reset().map(|()| None)),
                    };
                    let reply = InferenceReply {
                        observation_tick,
                        result,
                        wall_s: start.elapsed().as_secs_f64(),
                        output: policy.drain_output(),
                    };
                    if reply_tx.send(reply).is_err() {
                        break;
                    }
                }
            })
            .map_err(|_| InferenceError::Stopped)?;
        Ok(Self {
            info,
            requests: Some(request_tx),
            replies: reply_rx,
            pending: None,
            pending_output: Vec::new(),
            thread: Some(thread),
        })
    }

    /// The policy's identity and action layout.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// Plugin output that arrived with a reset (inference replies carry their own).
    pub fn take_output(&mut self) -> Vec<PluginOutputLine> {
        std::mem::take(&mut self.pending_output)
    }

    /// The request in flight, if any.
    pub fn pending(&self) -> Option<Pending> {
        self.pending
    }

    /// Hands an observation to the policy thread.
    pub fn request(&mut self, observation: Observation) -> Result<(), InferenceError> {
        if let Some(p) = self.pending {
            return Err(InferenceError::Busy(p.observation_tick));
        }
        let pending = Pending {
            observation_tick: observation.tick,
            robot_time_s: observation.robot_time_s,
            sent: Instant::now(),
        };
        let tx = self.requests.as_ref().ok_or(InferenceError::Stopped)?;
        tx.try_send(Job::Infer(Box::new(observation)))
            .map_err(|_| InferenceError::Stopped)?;
        self.pending = Some(pending);
        Ok(())
    }

    /// Resets the policy's episode state and waits up to `timeout` for it (never while a
    /// request is in flight).
    pub fn reset(&mut self, timeout: Duration) -> Result<Result<(), PolicyError>, InferenceError> {
        if let Some(p) = self.pending {
            return Err(InferenceError::Busy(p.observation_tick));
        }
        let tx = self.requests.as_ref().ok_or(InferenceError::Stopped)?;
        tx.try_send(Job::Reset)
            .map_err(|_| InferenceError::Stopped)?;
        match self.replies.recv_timeout(timeout) {
            Ok(reply) => {
                self.pending_output.extend(reply.output);
                Ok(reply.result.map(|_| ()))
            }
            Err(RecvTimeoutError::Timeout) => Err(InferenceError::Timeout),
            Err(RecvTimeoutError::Disconnected) => Err(InferenceError::Stopped),
        }
    }

    /// The answer, if it has arrived.
    pub fn try_take(&mut self) -> Result<Option<InferenceReply>, InferenceError> {
        match self.replies.try_recv() {
            Ok(reply) => {
                self.pending = None;
                Ok(Some(reply))
            }
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => Err(InferenceError::Stopped),
        }
    }

    /// Waits up to `timeout` of wall time for the answer (lock-step only).
    pub fn wait(&mut self, timeout: Duration) -> Result<Option<InferenceReply>, InferenceError> {
        match self.replies.recv_timeout(timeout) {
            Ok(reply) => {
                self.pending = None;
                Ok(Some(reply))
            }
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err(InferenceError::Stopped),
        }
    }
}

impl Drop for InferenceWorker {
    fn drop(&mut self) {
        // Closing the request queue ends the thread after its current inference. A policy that
        // hangs is left behind rather than joined: it must never hang the supervisor.
        self.requests.take();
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
    use policy_api::{ActionConvention, ActionSpace, RotationConvention};

    struct Slow(Duration);

    impl Policy for Slow {
        fn info(&self) -> PolicyInfo {
            PolicyInfo {
                name: "slow".into(),
                version: "1".into(),
                convention: ActionConvention {
                    space: ActionSpace::AbsoluteTcpPose,
                    rotation: RotationConvention::RollPitchYaw,
                },
                chunk_length: 1,
                weights_sha256: None,
            }
        }
        fn reset(&mut self) -> Result<(), PolicyError> {
            Ok(())
        }
        fn infer(&mut self, o: &Observation) -> Result<ActionChunk, PolicyError> {
            std::thread::sleep(self.0);
            Ok(ActionChunk {
                observation_tick: o.tick,
                convention: self.info().convention,
                actions: vec![o.state.clone()],
            })
        }
    }

    fn observation(tick: u64) -> Observation {
        Observation {
            tick,
            robot_time_s: tick as f64 / 15.0,
            prompt: "p".into(),
            state: vec![0.0; 6],
            side_camera: None,
            wrist_camera: None,
            ultrasound: None,
            wrench: [0.0; 6],
        }
    }

    #[test]
    fn requests_never_block_and_answers_arrive() {
        let mut w = InferenceWorker::spawn(Box::new(Slow(Duration::from_millis(50)))).unwrap();
        w.reset(Duration::from_secs(5)).unwrap().unwrap();
        w.request(observation(3)).unwrap();
        assert_eq!(w.request(observation(4)), Err(InferenceError::Busy(3)));
        assert!(w.try_take().unwrap().is_none());
        let reply = w.wait(Duration::from_secs(5)).unwrap().unwrap();
        assert_eq!(reply.observation_tick, 3);
        assert!(w.pending().is_none());
    }

    #[test]
    fn a_hung_policy_does_not_hang_the_caller() {
        let mut w = InferenceWorker::spawn(Box::new(Slow(Duration::from_secs(30)))).unwrap();
        w.request(observation(0)).unwrap();
        assert!(w.wait(Duration::from_millis(20)).unwrap().is_none());
        let start = Instant::now();
        drop(w);
        assert!(start.elapsed() < Duration::from_secs(1));
    }
}
