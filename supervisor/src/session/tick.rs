//! The tick loop of a session (DESIGN.md section 3) and what one tick does: read the state,
//! take operator commands, move the chunk pipeline on, pick the nominal step, filter it, log
//! the decision, send the command, advance the state machine and score the view.

use super::*;

impl Run {
    pub(super) fn read(&self, robot: RobotState) -> Reading {
        let tcp = robot.tcp_pose;
        let axis = probe_axis(&tcp);
        let force = Vector3::new(robot.tcp_force[0], robot.tcp_force[1], robot.tcp_force[2]);
        let (surface_distance_m, normal) = match &self.skin {
            Some(skin) => {
                let p = tcp.translation.vector;
                let n = skin.normal_at(p.x, p.y);
                // Signed distance of the probe face above the registered skin, along its
                // normal; the skin normal is the one where the probe axis meets the skin.
                (
                    Some((p.z - skin.height_at(p.x, p.y)) * n.z),
                    Some(skin.estimate(&tcp).normal),
                )
            }
            None => (None, None),
        };
        Reading {
            axial_force_n: -force.dot(&axis),
            robot,
            tcp,
            surface_distance_m,
            normal,
        }
    }

    pub(super) fn tilt(&self, r: &Reading) -> f64 {
        let reference = r.normal.map_or(Vector3::z(), |n| n);
        angle_between(&probe_axis(&r.tcp), &-reference)
    }

    pub(super) fn filter_state(
        &self,
        r: &Reading,
        commanded: &Isometry3<f64>,
        previous: &Step,
    ) -> FilterState {
        let q = r.robot.q;
        let j = self.kin.jacobian(&q);
        let limits = self.kin.limits();
        let in_contact = r.axial_force_n > self.limits.force.contact_threshold_n;
        // The normal and its bound where the commanded probe axis meets the skin: the filter
        // tilts and moves from the commanded pose.
        let estimate = self.skin.as_ref().map(|skin| skin.estimate(commanded));
        FilterState {
            tick: self.tick,
            tick_period_s: TICK_S,
            commanded_pose: Pose::from_isometry(commanded),
            previous_step: *previous,
            measured_pose: Pose::from_isometry(&r.tcp),
            measured_wrench: Wrench {
                force_n: [
                    r.robot.tcp_force[0],
                    r.robot.tcp_force[1],
                    r.robot.tcp_force[2],
                ],
                torque_n_m: [
                    r.robot.tcp_force[3],
                    r.robot.tcp_force[4],
                    r.robot.tcp_force[5],
                ],
            },
            measurement_age_s: self.driver.measurement_age_s(&r.robot),
            joints: JointState {
                positions_rad: q,
                jacobian: std::array::from_fn(|row| std::array::from_fn(|col| j[(row, col)])),
                lower_rad: std::array::from_fn(|i| limits[i].lower_rad),
                upper_rad: std::array::from_fn(|i| limits[i].upper_rad),
            },
            contact_normal: estimate.map(|e| e.normal.into()),
            normal_bound: estimate.map_or(NormalBound::Unknown, |e| e.bound),
            stiffness: self.estimator.bounds(),
            surface: self.skin.as_ref().map(|skin| skin.spec.clone()),
            scanning: in_contact
                && matches!(self.state, SupervisorState::Scan | SupervisorState::Hold),
        }
    }

    pub(super) fn step_limits(&self, speed_m_s: f64) -> StepLimits {
        StepLimits::new(
            speed_m_s,
            self.limits.speed.angular_rad_s,
            self.limits.acceleration.linear_m_s2,
            self.limits.acceleration.angular_rad_s2,
            TICK_S,
        )
    }

    pub(super) fn tick_loop(&mut self) {
        let mut next_s = self.now_s();
        loop {
            let reading = match self.wait_state(next_s) {
                Ok(s) => self.read(s),
                Err(e) => {
                    self.fault("driver", "state_lost", e);
                    match self.await_reconnect() {
                        Some(next) => {
                            next_s = next;
                            continue;
                        }
                        None => return,
                    }
                }
            };
            let t0 = Instant::now();
            let now = reading.robot.timestamp_s;
            next_s = now + TICK_S;
            let view = self.status_view(Some(&reading));
            if now >= self.next_status_s {
                self.next_status_s = now + self.config.operator.status_every_s;
                self.operator.show(&view);
            }
            for command in self.operator.poll(&view) {
                self.log_operator(&command);
                self.on_operator(command, &reading);
            }
            if let Some(f) = self.driver.fault()
                && self.state.moves()
            {
                self.fault("driver", fault_code(&f), format!("{f:?}"));
            }
            if self.recorder_failed.load(Ordering::Relaxed) && !self.audit_failed {
                self.audit_failed = true;
                self.driver.stop();
                self.note_fault(
                    "audit",
                    "robot_state_refused",
                    "the audit log refused a robot state",
                );
            }
            if self.state.moves() && self.audit_failed {
                self.fault(
                    "audit",
                    "log_refused",
                    "the audit log refused a record".into(),
                );
            }
            self.check_free_space_force(&reading);
            match self.state {
                SupervisorState::SafeStop | SupervisorState::Fault => {
                    if self.audit_failed {
                        self.transition(SupervisorState::Done, "audit log failed: arm stopped");
                        self.end("audit log failed");
                        return;
                    }
                    continue;
                }
                SupervisorState::Done => {
                    if self.report.end_reason.is_empty() {
                        self.end("session complete");
                    }
                    return;
                }
                _ => {}
            }
            self.update_estimator(&reading);
            if self.state == SupervisorState::Scan {
                self.advance_pipeline(&reading);
            }
            let sensors_s = t0.elapsed().as_secs_f64();
            if !self.state.moves() {
                continue;
            }
            // Taking answers and logging images may have taken a while: decide on the newest
            // state.
            let reading = self.newest_reading(reading);
            let (commanded, previous) = self.commanded.unwrap_or((reading.tcp, Step::default()));
            let nominal = self.nominal(&reading, &commanded, &previous);
            let state = self.filter_state(&reading, &commanded, &previous);
            let t1 = Instant::now();
            let decision = self.filter.tick(&state, &nominal);
            let filter_s = t1.elapsed().as_secs_f64();
            let t2 = Instant::now();
            self.log_tick(&state, nominal, &decision, &reading);
            let log_s = t2.elapsed().as_secs_f64();
            if self.audit_failed {
                continue;
            }
            let t3 = Instant::now();
            match decision.outcome {
                Outcome::Command(command) => {
                    let target = command.target_pose();
                    let step = command.step();
                    if let Err(e) = self.driver.command(command) {
                        self.fault("driver", "command_refused", e.to_string());
                        continue;
                    }
                    self.commanded = Some((target, step));
                }
                Outcome::SafeStop { reason } => {
                    self.fault("filter", "safe_stop", reason);
                    continue;
                }
            }
            let driver_s = t3.elapsed().as_secs_f64();
            if self.fallback_streak(decision.fallback.is_some()) {
                continue;
            }
            self.samples.sensors.push(sensors_s);
            self.samples.filter.push(filter_s);
            self.samples.log.push(log_s);
            self.samples.driver.push(driver_s);
            self.samples.total.push(t0.elapsed().as_secs_f64());
            self.score(&reading);
            self.advance(&reading);
        }
    }

    /// Counts consecutive ticks on a fallback; at `policy.max_fallback_s` of them (a policy
    /// whose every step is refused would otherwise keep the arm in a hold indefinitely) it is
    /// a fault: the supervisor retracts and then hands over to the operator. True when it
    /// fired.
    pub(super) fn fallback_streak(&mut self, fell_back: bool) -> bool {
        if !fell_back || self.state == SupervisorState::Retract {
            self.fallbacks_in_a_row = 0;
            return false;
        }
        self.fallbacks_in_a_row += 1;
        let limit = (self.config.policy.max_fallback_s / TICK_S)
            .round()
            .max(1.0) as u32;
        if self.fallbacks_in_a_row < limit {
            return false;
        }
        let message = format!(
            "{} consecutive ticks ({:.2} s) on a fallback: retracting, then the operator",
            self.fallbacks_in_a_row,
            f64::from(self.fallbacks_in_a_row) * TICK_S
        );
        self.fallbacks_in_a_row = 0;
        self.note_fault("filter", "fallback_streak", &message);
        self.log(FaultRecord {
            robot_time_ns: self.now_ns(),
            source: "filter".into(),
            code: "fallback_streak".into(),
            message: message.clone(),
        });
        self.operator
            .notify(&format!("FAULT (filter/fallback_streak): {message}"));
        self.plan.clear();
        self.hold_until_s = None;
        self.hand_over_after_retract = true;
        self.transition(SupervisorState::Retract, &message);
        true
    }

    /// A reading of several newtons while the registered surface is far away cannot be
    /// contact: the F/T sensor has drifted, and the filter's force limits would be wrong.
    pub(super) fn check_free_space_force(&mut self, r: &Reading) {
        let force = Vector3::new(
            r.robot.tcp_force[0],
            r.robot.tcp_force[1],
            r.robot.tcp_force[2],
        );
        if self.state.moves()
            && r.surface_distance_m
                .is_some_and(|d| d > FREE_SPACE_DISTANCE_M)
            && force.norm() > FREE_SPACE_FORCE_N
        {
            self.fault(
                "sensor",
                "ft_bias",
                format!(
                    "F/T reads {:.1} N with the skin {:.0} mm away: bias drift",
                    force.norm(),
                    r.surface_distance_m.unwrap_or(0.0) * 1e3
                ),
            );
        }
    }

    pub(super) fn update_estimator(&mut self, r: &Reading) {
        if let Some(d) = r.surface_distance_m
            && r.axial_force_n > self.limits.force.contact_threshold_n
            && d < 0.0
        {
            // A sample the estimator refuses (out of range) is simply not used.
            let _ = self.estimator.update(-d, r.axial_force_n);
        }
    }

    pub(super) fn on_operator(&mut self, command: OperatorCommand, r: &Reading) {
        use SupervisorState::*;
        match (&command, self.state) {
            (OperatorCommand::Pause, Scan) => {
                self.plan.clear();
                self.hold_until_s = None;
                self.transition(Hold, "operator pause");
            }
            (OperatorCommand::Resume, Hold) if self.hold_until_s.is_none() => {
                self.transition(Scan, "operator resume")
            }
            (OperatorCommand::Finish, Scan | Hold) => {
                self.view_acquired(r.robot.timestamp_s, "view acquired (operator)");
            }
            (OperatorCommand::Abort, Survey | Approach | Contact | Scan | Hold) => {
                self.plan.clear();
                self.transition(Retract, "operator abort");
            }
            (OperatorCommand::Abort, SafeStop) | (OperatorCommand::Acknowledge, SafeStop) => {
                self.acknowledge(r);
            }
            (OperatorCommand::MarkFrame(_), _) => {}
            _ => self.refuse(&command),
        }
    }

    /// The robot's state stream is lost (the link failed, or the robot went silent); the
    /// control program's watchdog has stopped the arm. Waits for the operator, with the status
    /// clock running on the wall clock from the last state: an acknowledgement re-arms the
    /// driver, which reconnects, and the session goes on as after any safe stop (the retract);
    /// an abort, or a re-arm that fails, ends it. Returns the robot time of the next tick.
    fn await_reconnect(&mut self) -> Option<f64> {
        let lost_at = Instant::now();
        let last_s = self.now_s();
        loop {
            let view = StatusView {
                robot_time_s: last_s + lost_at.elapsed().as_secs_f64(),
                ..self.status_view(None)
            };
            if view.robot_time_s >= self.next_status_s {
                self.next_status_s = view.robot_time_s + self.config.operator.status_every_s;
                self.operator.show(&view);
            }
            for command in self.operator.poll(&view) {
                match command {
                    OperatorCommand::Acknowledge => {
                        if let Err(e) = self.driver.rearm(Duration::from_secs(10)) {
                            self.end(&format!("robot state lost; re-arm failed: {e}"));
                            return None;
                        }
                        self.log_text(2, "driver reconnected by the operator's re-arm".into());
                        return match self.wait_state(self.now_s() + TICK_S) {
                            Ok(s) => {
                                let r = self.read(s);
                                self.acknowledge(&r);
                                Some(r.robot.timestamp_s + TICK_S)
                            }
                            Err(e) => {
                                self.end(&format!("robot state lost after the re-arm: {e}"));
                                None
                            }
                        };
                    }
                    OperatorCommand::Abort => {
                        self.end("robot state lost; aborted by the operator");
                        return None;
                    }
                    other => self.refuse(&other),
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// After an acknowledgement: re-arm the driver, then retract (or end if it cannot move).
    pub(super) fn acknowledge(&mut self, r: &Reading) {
        if self.driver.fault().is_some()
            && let Err(e) = self.driver.rearm(Duration::from_secs(10))
        {
            let why = format!("re-arm failed: {e}");
            self.transition(SupervisorState::Done, &why);
            return;
        }
        self.commanded = None;
        if self.audit_failed {
            self.transition(SupervisorState::Done, "audit log failed");
            return;
        }
        if self.report.safe_stops > MAX_SAFE_STOPS {
            self.transition(
                SupervisorState::Done,
                "acknowledged after repeated safe stops: the operator takes over",
            );
            return;
        }
        let near = r
            .surface_distance_m
            .is_none_or(|d| d < self.config.task.retract_m);
        if near {
            self.transition(SupervisorState::Retract, "acknowledged: retracting");
        } else {
            self.transition(
                SupervisorState::Done,
                "acknowledged: already clear of the patient",
            );
        }
    }

    /// The nominal step of this tick.
    pub(super) fn nominal(
        &mut self,
        r: &Reading,
        commanded: &Isometry3<f64>,
        previous: &Step,
    ) -> Vec<f64> {
        let near = r
            .surface_distance_m
            .is_none_or(|d| d < self.limits.speed.near_distance_m);
        let speed = if near {
            self.limits.speed.near_m_s
        } else {
            self.limits.speed.free_m_s
        };
        self.plan_target = None;
        let step = match self.state {
            SupervisorState::Survey => {
                match self.survey.as_ref().and_then(|p| p.waypoints.get(p.next)) {
                    Some(waypoint) => {
                        motion::toward(commanded, waypoint, previous, &self.step_limits(speed))
                    }
                    None => Step::default(),
                }
            }
            SupervisorState::Approach => motion::toward(
                commanded,
                &self.scan_pose,
                previous,
                &self.step_limits(speed),
            ),
            SupervisorState::Contact => motion::along_axis(
                commanded,
                1.0,
                previous,
                &self.step_limits(self.limits.speed.into_tissue_m_s),
            ),
            SupervisorState::Scan => match self.plan.target(self.tick) {
                Some(target) => {
                    self.plan_target = Some(target);
                    let executed = match &self.perturbation {
                        Some(p) => p.apply(&target, r.robot.timestamp_s - self.state_since_s),
                        None => target,
                    };
                    return Step::between(commanded, &executed).to_array().to_vec();
                }
                None => Step::default(),
            },
            SupervisorState::Hold => Step::default(),
            SupervisorState::Retract => {
                let from = *self.retract_from.get_or_insert(*commanded);
                let done = (commanded.translation.vector - from.translation.vector).norm();
                let left = self.config.task.retract_m - done;
                motion::along_axis(
                    commanded,
                    -left.max(0.0),
                    previous,
                    &self.step_limits(self.limits.speed.near_m_s),
                )
            }
            _ => Step::default(),
        };
        step.to_array().to_vec()
    }

    /// State changes the tick's outcome implies.
    pub(super) fn advance(&mut self, r: &Reading) {
        let now = r.robot.timestamp_s;
        let since = now - self.state_since_s;
        // A scripted motion that the filter keeps from finishing (its constraints bind the
        // whole way) must not run forever: it becomes a fault for the operator.
        if let Some(limit) = scripted_time_limit_s(self.state)
            && since > limit
        {
            let message = format!(
                "{} did not complete within {limit} s of robot time",
                self.state.name()
            );
            self.fault("supervisor", "state_timeout", message);
            return;
        }
        match self.state {
            SupervisorState::Survey => {
                let waypoint = self
                    .survey
                    .as_ref()
                    .and_then(|p| p.waypoints.get(p.next).copied());
                if let (Some((commanded, _)), Some(waypoint)) = (self.commanded, waypoint)
                    && motion::reached(&commanded, &waypoint, ARRIVAL.0, ARRIVAL.1)
                {
                    // Rendering or capturing the view and fusing the views take longer than the
                    // driver's command deadline: hold the arm at the viewpoint meanwhile (the
                    // next command starts from rest).
                    self.driver.stop();
                    self.commanded = Some((commanded, Step::default()));
                    match self.survey_viewpoint_reached(r) {
                        Err(why) => self.refuse_session(&why),
                        Ok(()) if self.survey.is_none() => {
                            self.transition(SupervisorState::Approach, "survey complete");
                        }
                        Ok(()) => {}
                    }
                }
            }
            SupervisorState::Approach => {
                if let Some((commanded, _)) = self.commanded
                    && motion::reached(&commanded, &self.scan_pose, ARRIVAL.0, ARRIVAL.1)
                {
                    if self.config.task.descend_before_scan {
                        self.transition(SupervisorState::Contact, "at the scan pose");
                    } else {
                        self.transition(
                            SupervisorState::Scan,
                            "at the scan pose: policy in the loop",
                        );
                    }
                }
            }
            SupervisorState::Contact => {
                let target =
                    0.5 * (self.limits.force.scan_min_n + self.limits.force.scan_max_n) - 1.0;
                if r.axial_force_n >= target {
                    self.transition(
                        SupervisorState::Scan,
                        "scanning force reached: policy in the loop",
                    );
                }
            }
            SupervisorState::Scan => {
                self.report.scan_ticks += 1;
                if since >= self.config.task.max_scan_s {
                    self.plan.clear();
                    self.transition(SupervisorState::Retract, "scan time limit reached");
                }
            }
            SupervisorState::Hold if self.hold_until_s.is_some_and(|t| now + 1e-9 >= t) => {
                self.transition(SupervisorState::Retract, "view held: retracting");
            }
            SupervisorState::Retract => {
                if let (Some((commanded, _)), Some(from)) = (self.commanded, self.retract_from) {
                    let done = (commanded.translation.vector - from.translation.vector).norm();
                    if done >= self.config.task.retract_m - 1e-4 {
                        if self.hand_over_after_retract {
                            self.end("retracted after repeated fallbacks: the operator takes over");
                        } else {
                            self.transition(SupervisorState::Done, "retracted");
                        }
                    }
                }
            }
            _ => {}
        }
    }

    /// Simulation only: the ground-truth success test; reaching the view is the sonographer's
    /// "view acquired" (logged as such).
    pub(super) fn score(&mut self, r: &Reading) {
        if self.state != SupervisorState::Scan {
            return;
        }
        let Some(truth) = self.truth.as_mut() else {
            return;
        };
        let velocity = Vector3::new(
            r.robot.tcp_speed[0],
            r.robot.tcp_speed[1],
            r.robot.tcp_speed[2],
        );
        let score = truth.score(
            self.report.scan_ticks,
            &r.tcp,
            &velocity,
            r.robot.timestamp_s,
        );
        let max = self.report.max_true_force_n.get_or_insert(0.0);
        *max = max.max(score.axial_force_n);
        self.report.scanning_force_ticks += u64::from(score.at_scanning_force);
        if self
            .report
            .closest_view
            .is_none_or(|c| score.tolerance_multiple < c.tolerance_multiple)
        {
            self.report.closest_view = Some(ClosestView {
                tolerance_multiple: score.tolerance_multiple,
                distance_mm: score.plane_distance_m * 1e3,
                angle_deg: score.plane_angle_rad.to_degrees(),
                force_n: score.axial_force_n,
            });
        }
        if score.succeeded && self.report.success != Some(true) {
            self.report.success = Some(true);
            self.report.success_tick = truth.succeeded_at();
            self.plan.clear();
            let detail = format!(
                "view reached: {:.1} mm and {:.1} deg from the target plane at {:.1} N",
                score.plane_distance_m * 1e3,
                score.plane_angle_rad.to_degrees(),
                score.axial_force_n
            );
            let action = OperatorAction {
                robot_time_ns: self.now_ns(),
                operator: crate::sensors::SCORER_OPERATOR.into(),
                action: "finish".into(),
                detail: format!("{detail}; utc {}", utc_now()),
            };
            self.log(action);
            self.view_acquired(r.robot.timestamp_s, &detail);
        }
    }

    /// The view is acquired: hold it for `task.hold_s`, then retract.
    pub(super) fn view_acquired(&mut self, now_s: f64, reason: &str) {
        self.plan.clear();
        self.hold_until_s = Some(now_s + self.config.task.hold_s);
        if self.state != SupervisorState::Hold {
            self.transition(SupervisorState::Hold, reason);
        }
    }

    pub(super) fn log_tick(
        &mut self,
        state: &FilterState,
        nominal: Vec<f64>,
        decision: &Decision,
        r: &Reading,
    ) {
        let interventions: Vec<String> = if decision.intervened() {
            let mut names: Vec<String> = decision
                .constraints
                .iter()
                .filter(|c| c.active)
                .map(|c| json_name(&c.kind))
                .collect();
            if decision.fallback.is_some() {
                names.push("fallback".into());
            }
            if names.is_empty() {
                names.push(json_name(&decision.solver.status));
            }
            names
        } else {
            Vec::new()
        };
        self.report.ticks += 1;
        if !interventions.is_empty() {
            self.report.interventions += 1;
            for name in &interventions {
                *self
                    .report
                    .interventions_by_constraint
                    .entry(name.clone())
                    .or_default() += 1;
            }
        }
        let outcome = match (&decision.outcome, &decision.fallback) {
            (Outcome::Command(c), None) => TickOutcome::Command {
                target_pose: pose_to_ur(&c.target_pose()),
            },
            (Outcome::Command(c), Some(f)) => {
                self.report.fallbacks += 1;
                TickOutcome::Fallback {
                    fallback: f.used.map_or("none".into(), |k| json_name(&k)),
                    reason: f.reason.clone(),
                    target_pose: Some(pose_to_ur(&c.target_pose())),
                }
            }
            (Outcome::SafeStop { reason }, _) => TickOutcome::Fallback {
                fallback: "safe_stop".into(),
                reason: reason.clone(),
                target_pose: None,
            },
        };
        let tilt = self.tilt(r);
        self.report.max_measured_force_n = self.report.max_measured_force_n.max(r.axial_force_n);
        self.report.max_tilt_deg = self.report.max_tilt_deg.max(tilt.to_degrees());
        let request = FilterRequest {
            state: state.clone(),
            limits: self.limits.clone(),
            settings: self.settings.clone(),
            nominal: Nominal::Step(nominal),
        };
        let record = TickRecord {
            tick: self.tick,
            robot_time_ns: robot_ns(r.robot.timestamp_s),
            supervisor_state: self.state.name().into(),
            request: self.audit_json(&request),
            decision: self.audit_json(decision),
            verifier: VerifierVerdict {
                passed: decision.verification.passed,
                violations: decision
                    .verification
                    .failures()
                    .iter()
                    .map(json_name)
                    .collect(),
            },
            interventions,
            outcome,
            plan_target: self.plan_target.take().map(|t| pose_to_ur(&t)),
            measured: TickMeasurements {
                force_n: r.axial_force_n,
                surface_distance_m: r.surface_distance_m,
                tilt_rad: tilt,
            },
        };
        self.log(record);
        self.tick += 1;
    }
}
