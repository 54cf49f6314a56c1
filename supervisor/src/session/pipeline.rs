//! The chunk pipeline of the scan: when the plan runs low, the images are captured (on the
//! capture thread), the observation goes to the policy (on its thread), the answer is validated
//! and converted, filtered by the chunk QP (on the chunk-QP thread) and merged into the plan.
//! In real time each stage is polled once a tick and the tick never waits for one; in
//! lock-step each stage is waited for at once (the policy at its due tick), so that a run is
//! reproducible. The tick QP filters every step whatever the chunk QP made of it.

use super::*;

/// A chunk in the chunk QP: what its record needs when the QP's answer comes.
pub(super) struct ChunkInQp {
    index: u64,
    observation_tick: u64,
    /// Tick of the first row given to the chunk QP.
    first_tick: u64,
    robot_time_ns: u64,
    submitted_robot_s: f64,
    digests: BTreeMap<String, String>,
    raw_actions: Vec<Vec<f64>>,
    /// The state and the rows the chunk QP was given.
    state: FilterState,
    upcoming: Vec<Pose>,
}

impl Run {
    /// Moves the pipeline on by one tick: takes a policy answer, a chunk-QP answer and
    /// captured images where they have arrived, and asks for the next chunk when the plan runs
    /// low.
    pub(super) fn advance_pipeline(&mut self, r: &Reading) {
        self.collect_chunk(r);
        if self.state == SupervisorState::Scan {
            self.collect_chunk_qp(r);
        }
        if self.state == SupervisorState::Scan {
            self.collect_capture(r);
        }
        if self.state == SupervisorState::Scan {
            self.maybe_request(r);
        }
        if self.state == SupervisorState::Scan && self.config.audit.frames_every_tick {
            self.record_frames(r);
        }
    }

    /// Captures and logs this tick's images where the pipeline has not ([`AuditConfig`]'s
    /// `frames_every_tick`, lock-step only: the capture is waited for).
    ///
    /// [`AuditConfig`]: crate::config::AuditConfig
    fn record_frames(&mut self, r: &Reading) {
        if self.frames_logged_tick == Some(self.tick) || self.capture.busy() {
            return;
        }
        let captured = self
            .capture
            .submit(r.robot.clone())
            .and_then(|()| self.capture.take(self.answer_wait()));
        match captured {
            Ok(Some(done)) => match done.result {
                Ok(frames) => self.log_frames(self.tick, &r.robot, &frames),
                Err(e) => self.fault("sensor", "frames", e.to_string()),
            },
            Ok(None) => self.fault(
                "sensor",
                "frames",
                "no images captured for the record within the lock-step wait".into(),
            ),
            Err(e) => self.fault("sensor", "frames", e.to_string()),
        }
    }

    /// Logs the images of tick `tick` (robot state `robot`), once per tick.
    fn log_frames(&mut self, tick: u64, robot: &RobotState, frames: &Frames) {
        if self.frames_logged_tick == Some(tick) {
            return;
        }
        self.frames_logged_tick = Some(tick);
        let stamp = Time::from_ns(robot_ns(robot.timestamp_s));
        for (topic, frame, image) in [
            (topics::ULTRASOUND, "ultrasound", &frames.ultrasound),
            (topics::SIDE_CAMERA, "side_camera", &frames.side),
            (topics::WRIST_CAMERA, "wrist_camera", &frames.wrist),
        ] {
            let raw = RawImage {
                timestamp: stamp,
                frame_id: frame.into(),
                width: image.width as u32,
                height: image.height as u32,
                encoding: if image.channels == 1 { "mono8" } else { "rgb8" }.into(),
                step: (image.width * image.channels) as u32,
                data: image.data.clone(),
            };
            self.log(audit_logs::Entry::Image {
                topic: topic.into(),
                image: raw,
            });
        }
    }

    fn collect_chunk(&mut self, r: &Reading) {
        let Some(pending) = self.worker.pending() else {
            return;
        };
        let deadline_s = self.limits.timing.chunk_deadline_s;
        let reply = if self.lock_step {
            if self.tick < pending.observation_tick + self.config.policy.lock_step_latency_ticks {
                return;
            }
            self.worker
                .wait(Duration::from_secs_f64(self.config.policy.lock_step_wait_s))
        } else {
            self.worker.try_take()
        };
        let reply = match reply {
            Ok(Some(reply)) => reply,
            Ok(None) => {
                let late = if self.lock_step {
                    true
                } else {
                    r.robot.timestamp_s - pending.robot_time_s > deadline_s
                };
                if late {
                    let within = if self.lock_step {
                        format!(
                            "{} s of wall time (lock-step)",
                            self.config.policy.lock_step_wait_s
                        )
                    } else {
                        format!("{deadline_s} s")
                    };
                    self.fault(
                        "policy",
                        "deadline",
                        format!(
                            "no chunk for the observation of tick {} within {within}",
                            pending.observation_tick
                        ),
                    );
                }
                return;
            }
            Err(InferenceError::Stopped) => {
                self.fault("policy", "stopped", "the policy thread has stopped".into());
                return;
            }
            Err(e) => {
                self.fault("policy", "inference", e.to_string());
                return;
            }
        };
        self.samples.inference.push(reply.wall_s);
        self.log_plugin_output(reply.output);
        match reply.result {
            Ok(Some(chunk)) => self.accept_chunk(chunk, r),
            Ok(None) => {}
            Err(e) => self.fault("policy", "error", e.to_string()),
        }
    }

    /// Logs a refused chunk; [`MAX_REFUSED_CHUNKS`] in a row are a fault.
    fn refuse_chunk(&mut self, record: ChunkRecord) {
        let why = record.rejection.clone().unwrap_or_default();
        self.report.chunks_refused += 1;
        self.refused_in_a_row += 1;
        self.log(record);
        if self.refused_in_a_row >= MAX_REFUSED_CHUNKS {
            self.fault(
                "policy",
                "chunks_refused",
                format!("{MAX_REFUSED_CHUNKS} chunks in a row refused; last: {why}"),
            );
        }
    }

    /// How long to wait for a thread's answer: in lock-step up to `policy.lock_step_wait_s` of
    /// wall time, in real time not at all.
    fn answer_wait(&self) -> Option<Duration> {
        self.lock_step
            .then(|| Duration::from_secs_f64(self.config.policy.lock_step_wait_s))
    }

    /// Validates and converts a chunk and hands its rows still to come to the chunk QP.
    fn accept_chunk(&mut self, chunk: ActionChunk, r: &Reading) {
        self.report.chunks += 1;
        let index = self.chunk_index;
        self.chunk_index += 1;
        let raw_actions = chunk.actions.clone();
        let observation_tick = chunk.observation_tick;
        let digests = std::mem::take(&mut self.digests);
        let (commanded, previous) = self.commanded.unwrap_or((r.tcp, Step::default()));
        let refused = |why: String| ChunkRecord {
            chunk_index: index,
            obs_tick: observation_tick,
            robot_time_ns: robot_ns(r.robot.timestamp_s),
            observation_digests: digests.clone(),
            raw_actions: raw_actions.clone(),
            request: serde_json::Value::Null,
            decision: serde_json::Value::Null,
            accepted: false,
            rejection: Some(why),
        };
        let poses = self
            .output_check()
            .check(&chunk, &self.state_row(&r.tcp))
            .map_err(|e| format!("validation: {e}"))
            .and_then(|checked| {
                self.chunk_poses(&checked, &commanded)
                    .map_err(|e| format!("conversion: {e}"))
            });
        let poses = match poses {
            Ok(p) => p,
            Err(why) => return self.refuse_chunk(refused(why)),
        };
        // Rows whose tick has passed are skipped before the chunk QP.
        let skip = (self.tick.saturating_sub(observation_tick) as usize).min(poses.len());
        let upcoming: Vec<Pose> = poses[skip..].iter().map(Pose::from_isometry).collect();
        if upcoming.is_empty() {
            return self.refuse_chunk(refused("every row's tick has passed".into()));
        }
        let state = self.filter_state(r, &commanded, &previous);
        if let Err(e) = self.chunk_qp.submit((state.clone(), upcoming.clone())) {
            self.fault("filter", "chunk_qp", e.to_string());
            return;
        }
        self.chunk_in_qp = Some(ChunkInQp {
            index,
            observation_tick,
            first_tick: observation_tick + skip as u64,
            robot_time_ns: robot_ns(r.robot.timestamp_s),
            submitted_robot_s: r.robot.timestamp_s,
            digests,
            raw_actions,
            state,
            upcoming,
        });
        if self.lock_step {
            self.collect_chunk_qp(r);
        }
    }

    /// Takes the chunk QP's answer when it has come (waiting for it in lock-step), logs the
    /// chunk and merges its rows still to come into the plan. A chunk QP still running at the
    /// chunk deadline is a fault.
    fn collect_chunk_qp(&mut self, r: &Reading) {
        let Some(in_qp) = self.chunk_in_qp.as_ref() else {
            return;
        };
        let deadline_s = self.limits.timing.chunk_deadline_s;
        let decision = match self.chunk_qp.take(self.answer_wait()) {
            Ok(Some(done)) => {
                self.samples.chunk_filter.push(done.wall_s);
                done.result
            }
            Ok(None) => {
                let waited_s = r.robot.timestamp_s - in_qp.submitted_robot_s;
                if self.lock_step || waited_s > deadline_s {
                    let message = format!(
                        "the chunk QP of chunk {} has run past the chunk deadline of \
                         {deadline_s} s",
                        in_qp.index
                    );
                    self.chunk_in_qp = None;
                    self.fault("filter", "chunk_qp_deadline", message);
                }
                return;
            }
            Err(e) => {
                self.chunk_in_qp = None;
                self.fault("filter", "chunk_qp", e.to_string());
                return;
            }
        };
        let Some(in_qp) = self.chunk_in_qp.take() else {
            return;
        };
        let filtered: Vec<Isometry3<f64>> = match &decision.filtered {
            Some(f) => f.iter().map(Pose::to_isometry).collect(),
            // The chunk QP could not solve: the tick QP still filters every step.
            None => in_qp.upcoming.iter().map(Pose::to_isometry).collect(),
        };
        let rejection = decision
            .nominal_rejected
            .as_ref()
            .map(|why| format!("chunk QP: {why}"));
        let request = FilterRequest {
            state: in_qp.state,
            limits: self.limits.clone(),
            settings: self.settings.clone(),
            nominal: Nominal::Chunk(in_qp.upcoming),
        };
        let record = ChunkRecord {
            chunk_index: in_qp.index,
            obs_tick: in_qp.observation_tick,
            robot_time_ns: in_qp.robot_time_ns,
            observation_digests: in_qp.digests,
            raw_actions: in_qp.raw_actions,
            request: self.audit_json(&request),
            decision: self.audit_json(&decision),
            accepted: rejection.is_none(),
            rejection,
        };
        if !record.accepted {
            return self.refuse_chunk(record);
        }
        self.refused_in_a_row = 0;
        self.log(record);
        self.plan.merge(in_qp.first_tick, &filtered, self.tick);
        self.chunk_arrived_s = Some(r.robot.timestamp_s);
    }

    /// Absolute poses of a validated chunk.
    fn chunk_poses(
        &self,
        chunk: &ActionChunk,
        commanded: &Isometry3<f64>,
    ) -> Result<Vec<Isometry3<f64>>, String> {
        let rot = chunk.convention.rotation;
        let mut at = *commanded;
        chunk
            .actions
            .iter()
            .map(|row| {
                let pose = rotation::row_to_pose(rot, row).map_err(|e| e.to_string())?;
                Ok(match chunk.convention.space {
                    ActionSpace::AbsoluteTcpPose => pose,
                    ActionSpace::DeltaTcpPose => {
                        at = Isometry3::from_parts(
                            (at.translation.vector + pose.translation.vector).into(),
                            pose.rotation * at.rotation,
                        );
                        at
                    }
                })
            })
            .collect()
    }

    /// Asks for the next chunk when the plan runs low and nothing is in flight: the images
    /// first where observations carry them (captured on their own thread), else the
    /// observation at once.
    fn maybe_request(&mut self, r: &Reading) {
        if self.worker.pending().is_some() || self.chunk_in_qp.is_some() || self.capture.busy() {
            return;
        }
        let length = self.worker.info().chunk_length.max(1) as f64;
        let remaining = self.plan.remaining(self.tick) as f64;
        if remaining >= self.config.policy.request_below_fraction * length {
            return;
        }
        if !self.config.sensors.images_in_observations {
            self.observe(self.tick, &r.robot, None);
            return;
        }
        if let Err(e) = self.capture.submit(r.robot.clone()) {
            self.fault("sensor", "frames", e.to_string());
            return;
        }
        self.capturing = Some((self.tick, r.robot.clone()));
        if self.lock_step {
            self.collect_capture(r);
        }
    }

    /// Takes the captured images when they are ready (waiting for them in lock-step) and
    /// sends the observation. Images still not captured when a frame would be stale are a
    /// sensor fault.
    fn collect_capture(&mut self, r: &Reading) {
        let Some((tick, robot)) = self.capturing.clone() else {
            return;
        };
        match self.capture.take(self.answer_wait()) {
            Ok(Some(done)) => {
                self.capturing = None;
                self.samples.capture.push(done.wall_s);
                match done.result {
                    Ok(frames) => self.observe(tick, &robot, Some(frames)),
                    Err(e) => self.fault("sensor", "frames", e.to_string()),
                }
            }
            Ok(None) => {
                let waited_s = r.robot.timestamp_s - robot.timestamp_s;
                if self.lock_step || waited_s > self.limits.timing.stale_ultrasound_s {
                    self.capturing = None;
                    self.fault(
                        "sensor",
                        "frames",
                        format!("no images captured within {waited_s:.2} s of robot time"),
                    );
                }
            }
            Err(e) => {
                self.capturing = None;
                self.fault("sensor", "frames", e.to_string());
            }
        }
    }

    /// Sends the policy the observation of tick `tick` (robot state `robot`, with `frames`
    /// where images are wanted), logging the images.
    fn observe(&mut self, tick: u64, robot: &RobotState, frames: Option<Frames>) {
        if let Some(f) = &frames {
            let age = robot.timestamp_s - f.ultrasound_time_s;
            if age > self.limits.timing.stale_ultrasound_s {
                self.fault(
                    "sensor",
                    "ultrasound_stale",
                    format!("ultrasound frame is {age:.2} s old (frozen?)"),
                );
                return;
            }
        }
        let observation = self.observation(tick, robot, frames.as_ref());
        self.digests = digests(&observation);
        if let Some(f) = &frames
            && self.config.audit.images
        {
            self.log_frames(tick, robot, f);
        }
        if let Err(e) = self.worker.request(observation) {
            self.fault("policy", "request", e.to_string());
        }
    }
}
