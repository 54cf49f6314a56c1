//! One 500 Hz cycle: the fast monitors, the plan (track, back off, hold, zero the sensor),
//! the lock-step waits, and the cycle thread that runs them on every RTDE state package.

use super::*;

/// The first step of a back-off, from where the arm is commanded now.
pub(super) fn back_off_segment(inner: &Inner, core: &Core, distance_m: f64) -> Option<Segment> {
    let state = core.state.as_ref()?;
    let q = core.last_cmd_q.unwrap_or(state.q);
    let from = match core.plan {
        Plan::Track(seg) | Plan::Retract { seg, .. } => seg.at(state.timestamp_s),
        _ => inner.kin.fk(&q),
    };
    Some(back_off_step(
        &inner.cfg,
        from,
        state.timestamp_s,
        distance_m,
    ))
}

/// A straight step of `distance_m` along the probe axis away from the patient, from `from` at
/// robot time `t0_s`, at the back-off speed.
fn back_off_step(cfg: &DriverConfig, from: Isometry3<f64>, t0_s: f64, distance_m: f64) -> Segment {
    // The TCP z axis points along the beam into the patient: back off along -z.
    let to = from * Isometry3::translation(0.0, 0.0, -distance_m);
    Segment {
        from,
        to,
        t0_s,
        duration_s: distance_m / cfg.back_off_speed_m_s,
    }
}

/// The plan after a back-off step has ended at `end` with `force_n` measured: another step
/// while the force is over the release threshold and the whole back-off stays within
/// [`BACK_OFF_MAX_M`], otherwise hold.
fn after_back_off_step(
    cfg: &DriverConfig,
    end: Isometry3<f64>,
    t_s: f64,
    force_n: f64,
    total_m: f64,
) -> Plan {
    // The sum of steps carries rounding: 1 nm of slack keeps the tenth 5 mm step in 50 mm.
    let next_total_m = total_m + cfg.back_off_m;
    if force_n > cfg.back_off_release_n && next_total_m <= BACK_OFF_MAX_M + 1e-9 {
        Plan::Retract {
            seg: back_off_step(cfg, end, t_s, cfg.back_off_m),
            total_m: next_total_m,
        }
    } else {
        Plan::Hold
    }
}

/// Run the fast monitors on a new state; trip a fault where one fails.
fn monitors(inner: &Inner, core: &mut Core, s: &RobotState, prev_t: Option<f64>) {
    let cfg = &inner.cfg;
    if let Some(p) = prev_t {
        let gap = s.timestamp_s - p;
        if !(gap > 0.0 && gap <= cfg.stale_robot_s) {
            core.trip(Fault::StaleState { gap_s: gap });
        }
    }
    if s.safety_mode == safety_mode::PROTECTIVE_STOP {
        core.protective_since_s.get_or_insert(s.timestamp_s);
    } else {
        core.protective_since_s = None;
    }
    if s.safety_mode != safety_mode::NORMAL {
        core.trip(Fault::SafetyStop {
            safety_mode: s.safety_mode,
        });
    }
    if core.armed {
        if s.runtime_state != runtime_state::PLAYING || s.program_status == Status::NotRunning {
            core.trip(Fault::ProgramNotRunning);
        } else if s.program_status.is_latched_stop() {
            core.trip(Fault::ProgramStop(s.program_status));
        }
    }
    let force_n = s.force_n();
    if force_n > cfg.reflex_force_n && !matches!(core.fault, Some(Fault::ForceReflex { .. })) {
        let was_clear = core.fault.is_none();
        core.trip(Fault::ForceReflex { force_n });
        if was_clear
            && core.armed
            && cfg.back_off_m > 0.0
            && let Some(seg) = back_off_segment(inner, core, cfg.back_off_m)
        {
            core.plan = Plan::Retract {
                seg,
                total_m: cfg.back_off_m,
            };
        }
    }
    if matches!(core.plan, Plan::Track(_) | Plan::Retract { .. })
        && let Some(cmd) = core.last_cmd_q
    {
        let error_rad = cmd
            .iter()
            .zip(&s.q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if error_rad > cfg.tracking_error_rad {
            core.trip(Fault::Tracking { error_rad });
        }
    }
    if let Plan::Track(seg) = core.plan
        && core.fault.is_none()
    {
        // The segment ends one target period after its command and the deadline is longer,
        // so at the deadline the commanded path is already at rest: the stop (mode HOLD)
        // only ends the servo's settling.
        let silent_s = if cfg.lock_step.is_some() {
            s.timestamp_s - seg.t0_s
        } else {
            ns_to_s(s.received_mono_ns.saturating_sub(core.commanded_at_ns))
        };
        if silent_s > cfg.command_deadline_s {
            core.trip(Fault::CommandDeadline { silent_s });
            core.event(format!(
                "command deadline: no command for {silent_s:.3} s (deadline {} s): stopping",
                cfg.command_deadline_s
            ));
        }
    }
    if !inner.kin.within_limits(&s.q, cfg.joint_margin_rad) {
        let joint = (0..6)
            .find(|&i| {
                let l = inner.kin.limits()[i];
                s.q[i] < l.lower_rad + cfg.joint_margin_rad
                    || s.q[i] > l.upper_rad - cfg.joint_margin_rad
            })
            .unwrap_or(0);
        core.trip(Fault::JointLimit { joint });
    }
}

/// Decide this cycle's mode and joint targets.
fn plan_cycle(inner: &Inner, core: &mut Core, s: &RobotState, dt: f64) -> (Mode, Joints) {
    let cfg = &inner.cfg;
    // Any fault but a force reflex with its back-off in progress means hold.
    let backing_off = matches!(core.fault, Some(Fault::ForceReflex { .. }))
        && matches!(core.plan, Plan::Retract { .. });
    let may_move = (core.fault.is_none() || backing_off) && core.armed;
    if !may_move && (!matches!(core.plan, Plan::ZeroFt) || core.fault.is_some()) {
        core.plan = Plan::Hold;
    }
    // While the program holds a latched stop (its own reflex retreating along the tool axis, its
    // watchdog, a refused target) it ignores servo targets, and only HOLD lets it re-arm once
    // its own motion has ended: hold, and let a back-off in progress start its step again from
    // where the arm is once the program servos again.
    if s.program_status.is_latched_stop() {
        if let Plan::Retract { total_m, .. } = core.plan {
            core.plan = Plan::Retract {
                seg: back_off_step(cfg, inner.kin.fk(&s.q), s.timestamp_s, cfg.back_off_m),
                total_m,
            };
        }
        core.last_cmd_q = Some(s.q);
        return (Mode::Hold, s.q);
    }
    let seg = match core.plan {
        Plan::Hold => {
            core.last_cmd_q = Some(s.q);
            return (Mode::Hold, s.q);
        }
        Plan::ZeroFt => {
            core.last_cmd_q = Some(s.q);
            return (Mode::ZeroFt, s.q);
        }
        Plan::Track(seg) | Plan::Retract { seg, .. } => seg,
    };
    let last = core.last_cmd_q.unwrap_or(s.q);
    let pose = seg.at(s.timestamp_s);
    match inner.kin.ik(&pose, &last) {
        Ok(q) => {
            let step = q
                .iter()
                .zip(&last)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let max_step = (cfg.max_joint_speed_rad_s * dt).min(contract::MAX_STEP_RAD);
            if step > max_step {
                core.trip(Fault::InvalidTarget(format!(
                    "joint step {step:.4} rad in one cycle"
                )));
                core.plan = Plan::Hold;
                core.last_cmd_q = Some(s.q);
                return (Mode::Hold, s.q);
            }
            if !inner.kin.within_limits(&q, cfg.joint_margin_rad) {
                core.trip(Fault::InvalidTarget(
                    "target within the joint limit margin".into(),
                ));
                core.plan = Plan::Hold;
                core.last_cmd_q = Some(s.q);
                return (Mode::Hold, s.q);
            }
            if let Plan::Retract { total_m, .. } = core.plan
                && seg.done(s.timestamp_s)
            {
                core.plan = after_back_off_step(cfg, pose, s.timestamp_s, s.force_n(), total_m);
            }
            core.last_cmd_q = Some(q);
            (Mode::Servo, q)
        }
        Err(e) => {
            core.trip(Fault::InvalidTarget(e.to_string()));
            core.plan = Plan::Hold;
            core.last_cmd_q = Some(s.q);
            (Mode::Hold, s.q)
        }
    }
}

/// Longest wall-clock wait at the clock gate, s: a supervisor's checks between two robot-time
/// waits (a policy's first inference on a CPU, a surface fit) can take seconds.
const CLOCK_GATE_TIMEOUT_S: f64 = 60.0;

/// With `lock_step`: at the clock gate ([`Driver::gate_clock`]), wait until the gate moves on
/// (a later `gate_clock`, or a driver call waiting on the robot). A wait past
/// [`CLOCK_GATE_TIMEOUT_S`] opens the gate for good (logged): the run goes on, free-running,
/// rather than hang.
fn clock_gate<'a>(
    inner: &'a Inner,
    mut core: MutexGuard<'a, Core>,
    s: &RobotState,
) -> MutexGuard<'a, Core> {
    let deadline = Instant::now() + Duration::from_secs_f64(CLOCK_GATE_TIMEOUT_S);
    loop {
        let gated = core.clock_gate_s.is_some_and(|g| s.timestamp_s >= g)
            && !inner.stop.load(Ordering::Relaxed);
        if !gated {
            return core;
        }
        inner.changed.notify_all();
        let now = Instant::now();
        if now >= deadline {
            core.event("clock gate: not moved on within the timeout; running free".into());
            core.clock_gate_s = None;
            return core;
        }
        core = inner
            .changed
            .wait_timeout(core, deadline - now)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
}

/// With `lock_step`: at a tick boundary while tracking (one target period after the current
/// segment began), wait for the next command. A command that arrives before the check already
/// started a new segment at this state, so the check passes at once.
fn tick_boundary<'a>(
    inner: &'a Inner,
    lock_step: &LockStep,
    mut core: MutexGuard<'a, Core>,
    s: &RobotState,
) -> MutexGuard<'a, Core> {
    let period = inner.cfg.target_period_s;
    let deadline = Instant::now() + Duration::from_secs_f64(lock_step.tick_timeout_s);
    loop {
        let due_t0 = match core.plan {
            Plan::Track(seg)
                if core.armed
                    && core.fault.is_none()
                    && s.timestamp_s + 1e-9 >= seg.t0_s + period =>
            {
                Some(seg.t0_s)
            }
            _ => None,
        };
        let Some(t0) = due_t0 else { return core };
        if core.next_tick_s == Some(t0) || inner.stop.load(Ordering::Relaxed) {
            // Already gave up waiting on this segment.
            return core;
        }
        let now = Instant::now();
        if now >= deadline {
            core.event("tick sync: no command within the timeout".into());
            core.next_tick_s = Some(t0);
            return core;
        }
        inner.changed.notify_all();
        core = inner
            .changed
            .wait_timeout(core, deadline - now)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
}

/// Starts the cycle thread on `client`.
pub(super) fn spawn_cycle(
    inner: &Arc<Inner>,
    client: RtdeClient,
    outputs: Recipe,
    inputs: Recipe,
) -> std::io::Result<JoinHandle<RtdeClient>> {
    let i = inner.clone();
    inner.cycling.store(true, Ordering::SeqCst);
    std::thread::Builder::new()
        .name("ur7e-driver".into())
        .spawn(move || {
            let client = cycle_loop(&i, client, &outputs, &inputs);
            i.cycling.store(false, Ordering::SeqCst);
            client
        })
}

/// Ends the cycle on a failed connection: a `Connection` fault tripped under `core`'s lock,
/// the waiters woken, the client shut down and handed back for a re-arm.
fn connection_lost(
    inner: &Inner,
    mut core: MutexGuard<'_, Core>,
    client: RtdeClient,
    reason: String,
) -> RtdeClient {
    core.trip(Fault::Connection(reason));
    inner.changed.notify_all();
    drop(core);
    client.shutdown();
    client
}

/// The 500 Hz cycle until the driver stops or the connection fails; returns the client (shut
/// down) so that a re-arm can reconnect it.
fn cycle_loop(
    inner: &Inner,
    mut client: RtdeClient,
    outputs: &Recipe,
    inputs: &Recipe,
) -> RtdeClient {
    let mut prev_t: Option<f64> = None;
    let mut values = Vec::with_capacity(INPUT_NAMES.len());
    while !inner.stop.load(Ordering::Relaxed) {
        #[cfg(test)]
        {
            let stall = inner.core().stall.take();
            if let Some(d) = stall {
                std::thread::sleep(d);
            }
        }
        let received = client.receive_data();
        let t_recv = Instant::now();
        let texts = client.take_texts();
        let (recipe_id, raw) = match received {
            Ok(r) => r,
            Err(RtdeError::Timeout(d)) => {
                let mut core = inner.core();
                core.trip(Fault::StaleState {
                    gap_s: d.as_secs_f64(),
                });
                inner.changed.notify_all();
                continue;
            }
            Err(e) => return connection_lost(inner, inner.core(), client, e.to_string()),
        };
        let parsed = if recipe_id == outputs.id {
            RobotState::parse(&raw)
        } else {
            continue;
        };
        let state = match parsed {
            Ok(s) => RobotState {
                received_mono_ns: mono_ns_at(t_recv),
                ..s
            },
            Err(e) => return connection_lost(inner, inner.core(), client, e.to_string()),
        };
        let (mode, q, heartbeat) = {
            let mut core = inner.core();
            for t in texts {
                let level = if matches!(t.level, MessageLevel::Error | MessageLevel::Exception) {
                    "error"
                } else {
                    "info"
                };
                core.event(format!("robot {level}: {}", t.message));
            }
            core.state = Some(state.clone());
            monitors(inner, &mut core, &state, prev_t);
            core.subscribers.retain(|tx| {
                !matches!(
                    tx.try_send(state.clone()),
                    Err(TrySendError::Disconnected(_))
                )
            });
            if !core.lossless_subscribers.is_empty() {
                // Blocking sends happen outside the lock, so that the subscriber can call the
                // driver meanwhile; the tick boundary is checked after them.
                let lossless = std::mem::take(&mut core.lossless_subscribers);
                drop(core);
                let kept: Vec<_> = lossless
                    .into_iter()
                    .filter(|tx| tx.send(state.clone()).is_ok())
                    .collect();
                core = inner.core();
                core.lossless_subscribers.extend(kept);
            }
            if let Some(lock_step) = &inner.cfg.lock_step {
                core = tick_boundary(inner, lock_step, core, &state);
                core = clock_gate(inner, core, &state);
            }
            let dt = prev_t
                .map(|p| state.timestamp_s - p)
                .filter(|g| *g > 0.0)
                .unwrap_or(0.002);
            let (mode, q) = plan_cycle(inner, &mut core, &state, dt);
            core.heartbeat = core.heartbeat.wrapping_add(1);
            (mode, q, core.heartbeat)
        };
        prev_t = Some(state.timestamp_s);
        values.clear();
        values.extend(q.iter().map(|v| Value::Double(*v)));
        values.push(Value::Int32(heartbeat));
        values.push(Value::Int32(mode.code()));
        values.push(Value::Double(inner.cfg.program_reflex_force_n));
        let sent = client.send_inputs(inputs, &values);
        let latency_ns = u32::try_from(t_recv.elapsed().as_nanos()).unwrap_or(u32::MAX);
        let mut core = inner.core();
        if let Err(e) = sent {
            return connection_lost(inner, core, client, e.to_string());
        }
        core.cycles += 1;
        if core.latencies_ns.len() < LATENCY_SAMPLES {
            core.latencies_ns.push(latency_ns);
        } else {
            let i = core.latency_next;
            core.latencies_ns[i] = latency_ns;
        }
        core.latency_next = (core.latency_next + 1) % LATENCY_SAMPLES;
        drop(core);
        inner.changed.notify_all();
    }
    client.shutdown();
    client
}
