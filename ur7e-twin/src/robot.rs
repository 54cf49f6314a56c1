//! The simulated controller: joint servo dynamics, the robot's own protective stop, robot and
//! safety modes, RTDE registers, and the emulation of our control program's contract.

use nalgebra::{Isometry3, Vector3, Vector6};

use super::TwinConfig;
use super::dynamics::{ArmModel, GRAVITY_M_S2, Payload};
use crate::environment::Environment;
use ur7e_model::contract::{self, Mode, Status};
use ur7e_model::kinematics::{Joints, Ur7e};

mod variables;

pub use ur7e_model::modes::{robot_mode, runtime_state, safety_mode};

/// Something that happened in the twin, stamped with robot time.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TwinEvent {
    /// Robot time, s.
    pub time_s: f64,
    /// What happened.
    pub what: String,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Motion {
    /// Holding position (brakes or position control at rest).
    Hold,
    /// `servoj` to a target.
    Servo { target: Joints },
    /// Decelerating to rest at `decel_rad_s2`.
    Stopping { decel_rad_s2: f64 },
    /// `speedl` toward this TCP velocity (base frame, no rotation), m/s, at
    /// [`contract::REFLEX_RETREAT_ACCEL_M_S2`]: our program's reflex retreat.
    Speedl { velocity_m_s: Vector3<f64> },
}

/// State of our program's emulation.
#[derive(Clone, Debug)]
struct Program {
    status: Status,
    last_heartbeat: i32,
    quiet_cycles: u32,
    /// Distance the reflex has retreated since the last servo cycle, m (commanded).
    retreated_m: f64,
    /// The reflex's retreat moved the arm last cycle.
    retreating: bool,
}

/// Joint torque per motor current at the joint output (motor constant times the gear ratio),
/// N·m/A: base, shoulder and elbow are size-3 joints, the wrists size 1. Approximations that give
/// the few amperes a UR5e-sized arm draws holding itself.
const TORQUE_PER_AMPERE: Joints = [13.0, 13.0, 13.0, 9.3, 9.3, 9.3];
/// What the powered arm draws beyond its joints' mechanical power (electronics), A at 48 V.
const IDLE_ROBOT_CURRENT_A: f64 = 1.0;

/// Quantities derived from the motion each cycle (see `dynamics.rs`).
#[derive(Clone, Copy, Debug, Default)]
struct Derived {
    /// Actual joint accelerations, rad/s².
    qdd: Joints,
    /// Target joint accelerations, rad/s².
    target_qdd: Joints,
    /// Joint torques that move the arm as it moves and hold the contact, N·m (zero unpowered).
    torque: Joints,
    /// Joint torques the target trajectory needs, N·m (zero unpowered).
    target_torque: Joints,
    /// Mechanical power of the joints, W (negative braking).
    power_w: f64,
    /// Norm of the linear momentum, kg·m/s.
    momentum: f64,
    /// Linear acceleration of the flange, base frame, m/s².
    flange_acceleration: Vector3<f64>,
    /// Elbow joint centre, base frame, m.
    elbow_position: Vector3<f64>,
    /// Elbow joint centre's velocity, base frame, m/s.
    elbow_velocity: Vector3<f64>,
    /// Current the arm draws from the 48 V supply, A.
    robot_current_a: f64,
    /// Electrical energy drawn since start, J.
    energy_j: f64,
    /// Mechanical energy the joints absorbed braking since start, J.
    braking_j: f64,
}

/// The simulated robot controller.
pub struct Robot {
    cfg: TwinConfig,
    kin: Ur7e,
    env: Box<dyn Environment>,
    /// Robot time, s.
    pub time_s: f64,
    /// Cycles done.
    pub cycle: u64,
    q: Joints,
    qd: Joints,
    target_q: Joints,
    target_qd: Joints,
    motion: Motion,
    /// RTDE robot mode.
    pub robot_mode: i32,
    /// RTDE safety mode.
    pub safety_mode: i32,
    protective_since_s: Option<f64>,
    program: Option<Program>,
    /// Loaded program accepted from the secondary interface (restarted by dashboard `play`).
    pub program_loaded: bool,
    in_int: [i32; 48],
    in_double: [f64; 48],
    in_bits: u128,
    out_int: [i32; 48],
    out_double: [f64; 48],
    out_bits: u128,
    speed_slider: f64,
    raw_wrench: Vector6<f64>,
    ft_offset: Vector6<f64>,
    tcp_pose: Isometry3<f64>,
    tcp_speed: Vector6<f64>,
    flange_speed: Vector3<f64>,
    payload: Payload,
    io: variables::Io,
    derived: Derived,
    events: Vec<TwinEvent>,
    messages: Vec<String>,
}

impl Robot {
    /// A robot at the configured initial joints.
    pub fn new(cfg: TwinConfig, env: Box<dyn Environment>) -> Self {
        let kin = Ur7e::with_probe(&cfg.tool);
        let q = cfg.initial_q_rad;
        // The tool's mass sits half-way along it, from the flange to the probe face.
        let payload = Payload {
            mass_kg: cfg.payload_kg,
            cog_m: kin.flange_to_tcp().translation.vector * 0.5,
        };
        let mut r = Self {
            kin,
            env,
            time_s: 0.0,
            cycle: 0,
            q,
            qd: [0.0; 6],
            target_q: q,
            target_qd: [0.0; 6],
            motion: Motion::Hold,
            robot_mode: if cfg.powered_on {
                robot_mode::RUNNING
            } else {
                robot_mode::POWER_OFF
            },
            safety_mode: safety_mode::NORMAL,
            protective_since_s: None,
            program: None,
            program_loaded: false,
            in_int: [0; 48],
            in_double: [0.0; 48],
            in_bits: 0,
            out_int: [0; 48],
            out_double: [0.0; 48],
            out_bits: 0,
            speed_slider: 1.0,
            raw_wrench: Vector6::zeros(),
            ft_offset: Vector6::zeros(),
            tcp_pose: Isometry3::identity(),
            tcp_speed: Vector6::zeros(),
            flange_speed: Vector3::zeros(),
            payload,
            io: variables::Io::default(),
            derived: Derived::default(),
            events: Vec::new(),
            messages: Vec::new(),
            cfg,
        };
        r.update_sensors();
        r.update_effort();
        r
    }

    fn event(&mut self, what: impl Into<String>) {
        let what = what.into();
        tracing::info!(time_s = self.time_s, %what, "twin");
        self.events.push(TwinEvent {
            time_s: self.time_s,
            what,
        });
    }

    /// Events so far.
    pub fn events(&self) -> &[TwinEvent] {
        &self.events
    }

    /// Text messages for RTDE clients (drained).
    pub fn take_messages(&mut self) -> Vec<String> {
        std::mem::take(&mut self.messages)
    }

    /// Queue a text message for RTDE clients.
    pub fn message(&mut self, text: impl Into<String>) {
        self.messages.push(text.into());
    }

    /// Actual joints.
    pub fn q(&self) -> Joints {
        self.q
    }

    /// Actual joint speeds.
    pub fn qd(&self) -> Joints {
        self.qd
    }

    /// TCP pose (base frame).
    pub fn tcp_pose(&self) -> Isometry3<f64> {
        self.tcp_pose
    }

    /// Raw contact wrench (before F/T zeroing), base frame.
    pub fn raw_wrench(&self) -> Vector6<f64> {
        self.raw_wrench
    }

    /// The program's status register.
    pub fn program_status(&self) -> Status {
        Status::from_code(self.out_int[contract::OUT_STATUS])
    }

    /// Whether our program is running.
    pub fn program_running(&self) -> bool {
        self.program.is_some()
    }

    /// Replaces the F/T bias from the next cycle on.
    pub(crate) fn set_ft_bias(&mut self, bias: [f64; 6]) {
        self.cfg.ft_bias = bias;
    }

    fn tcp_force_reported(&self) -> Vector6<f64> {
        let bias = Vector6::from_row_slice(&self.cfg.ft_bias);
        self.raw_wrench + bias - self.ft_offset
    }

    /// Start our program (already validated). Refused unless the robot runs normally.
    pub fn start_program(&mut self) -> Result<(), String> {
        if self.robot_mode != robot_mode::RUNNING {
            return Err(format!(
                "robot is not running (robot mode {})",
                self.robot_mode
            ));
        }
        if self.safety_mode != safety_mode::NORMAL {
            return Err(format!(
                "robot is not in normal safety mode (safety mode {})",
                self.safety_mode
            ));
        }
        self.program_loaded = true;
        self.out_int[contract::OUT_CONTRACT] = contract::CONTRACT_VERSION;
        self.out_int[contract::OUT_STATUS] = Status::Ready.code();
        self.program = Some(Program {
            status: Status::Ready,
            last_heartbeat: self.in_int[contract::IN_HEARTBEAT],
            quiet_cycles: 0,
            retreated_m: 0.0,
            retreating: false,
        });
        self.motion = Motion::Hold;
        self.event("program usvla_servo started");
        Ok(())
    }

    /// Stop the running program (dashboard `stop`, a new upload, a protective stop).
    pub fn stop_program(&mut self, why: &str) {
        if self.program.take().is_some() {
            self.event(format!("program stopped: {why}"));
        }
        if !matches!(self.motion, Motion::Hold) {
            self.motion = Motion::Stopping {
                decel_rad_s2: contract::STOP_DECEL_RAD_S2,
            };
        }
    }

    /// Dashboard `power on`.
    pub fn power_on(&mut self) {
        if self.robot_mode == robot_mode::POWER_OFF {
            self.robot_mode = robot_mode::IDLE;
            self.event("powered on");
        }
    }

    /// Dashboard `power off`.
    pub fn power_off(&mut self) {
        self.stop_program("power off");
        self.robot_mode = robot_mode::POWER_OFF;
        self.qd = [0.0; 6];
        self.motion = Motion::Hold;
        self.event("powered off");
    }

    /// Dashboard `brake release`.
    pub fn brake_release(&mut self) -> bool {
        if self.robot_mode == robot_mode::IDLE {
            self.robot_mode = robot_mode::RUNNING;
            self.event("brakes released");
            true
        } else {
            self.robot_mode == robot_mode::RUNNING
        }
    }

    /// Dashboard `unlock protective stop`: refused before 5 s have passed.
    pub fn unlock_protective_stop(&mut self) -> Result<(), String> {
        match self.protective_since_s {
            None => Ok(()),
            Some(t) if self.time_s - t < safety_mode::PROTECTIVE_UNLOCK_DELAY_S => {
                Err("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop before unlocking".into())
            }
            Some(_) => {
                self.protective_since_s = None;
                self.safety_mode = safety_mode::NORMAL;
                self.event("protective stop unlocked");
                Ok(())
            }
        }
    }

    fn protective_stop(&mut self, why: String) {
        if self.safety_mode == safety_mode::PROTECTIVE_STOP {
            return;
        }
        self.safety_mode = safety_mode::PROTECTIVE_STOP;
        self.protective_since_s = Some(self.time_s);
        self.event(format!("protective stop: {why}"));
        self.message(format!("C153A0: Protective stop: {why}"));
        self.stop_program("protective stop");
        self.motion = Motion::Stopping {
            decel_rad_s2: self.cfg.protective_decel_rad_s2,
        };
    }

    /// The emulation of one cycle of `usvla_servo.script` (same checks in the same order).
    fn run_program(&mut self) {
        let Some(mut p) = self.program.take() else {
            return;
        };
        let hb = self.in_int[contract::IN_HEARTBEAT];
        let mode = Mode::from_code(self.in_int[contract::IN_MODE]);
        let limit_n = self.in_double[contract::IN_REFLEX_FORCE_N];
        if hb != p.last_heartbeat {
            p.last_heartbeat = hb;
            p.quiet_cycles = 0;
        } else {
            p.quiet_cycles += 1;
        }
        self.out_int[contract::OUT_HEARTBEAT_ECHO] = hb;
        let f = self.tcp_force_reported();
        let force_n = Vector3::new(f[0], f[1], f[2]).norm();
        let latched = p.status.is_latched_stop();
        let stop = Motion::Stopping {
            decel_rad_s2: contract::STOP_DECEL_RAD_S2,
        };
        let mut event = None;
        if p.quiet_cycles >= contract::WATCHDOG_CYCLES {
            if p.status != Status::Watchdog {
                p.status = Status::Watchdog;
                self.motion = stop;
                event = Some(format!(
                    "program watchdog stop after {} quiet cycles",
                    p.quiet_cycles
                ));
            }
        } else if limit_n > 0.0
            && force_n > limit_n
            && (!latched || p.status == Status::Reflex)
            && p.retreated_m < contract::REFLEX_RETREAT_MAX_M
        {
            if !latched {
                event = Some(format!(
                    "program force reflex at {force_n:.1} N: retreating"
                ));
            }
            p.status = Status::Reflex;
            // Along the tool axis (the beam, into the patient), backwards.
            let away = self.kin.fk(&self.q).rotation * -Vector3::z();
            self.motion = Motion::Speedl {
                velocity_m_s: away * contract::REFLEX_RETREAT_SPEED_M_S,
            };
            p.retreated_m += contract::REFLEX_RETREAT_SPEED_M_S * self.cfg.cycle_s();
            p.retreating = true;
        } else if limit_n > 0.0 && force_n > limit_n && !latched {
            p.status = Status::Reflex;
            self.motion = stop;
            event = Some(format!(
                "program force reflex stop at {force_n:.1} N (retreat spent)"
            ));
        } else if latched {
            if p.retreating {
                self.motion = stop;
                p.retreating = false;
            }
            if mode == Mode::Hold {
                p.status = Status::Ready;
                event = Some("program re-armed".to_string());
            }
        } else if mode == Mode::Servo {
            let target: Joints =
                std::array::from_fn(|i| self.in_double[contract::IN_Q_TARGET_FIRST + i]);
            let step = target
                .iter()
                .zip(&self.target_q)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let finite = target.iter().all(|x| x.is_finite()) && limit_n.is_finite();
            if !finite || step > contract::MAX_STEP_RAD || limit_n <= 0.0 {
                p.status = Status::BadTarget;
                self.motion = stop;
                event = Some(format!(
                    "program refused target (step {step:.4} rad, threshold {limit_n} N)"
                ));
            } else {
                p.status = Status::Servoing;
                p.retreated_m = 0.0;
                self.motion = Motion::Servo { target };
            }
        } else if mode == Mode::ZeroFt {
            if p.status == Status::Servoing {
                self.motion = stop;
            }
            if p.status != Status::FtZeroed {
                self.ft_offset = self.raw_wrench + Vector6::from_row_slice(&self.cfg.ft_bias);
                p.status = Status::FtZeroed;
                event = Some("F/T sensor zeroed".to_string());
            }
        } else {
            if p.status == Status::Servoing {
                self.motion = stop;
            }
            p.status = Status::Ready;
        }
        self.out_int[contract::OUT_STATUS] = p.status.code();
        self.program = Some(p);
        if let Some(e) = event {
            self.event(e);
        }
    }

    /// One cycle of `speedl`: the TCP twist moves toward `velocity_m_s` (no rotation) by at most
    /// [`contract::REFLEX_RETREAT_ACCEL_M_S2`] per second in its linear and its angular part, and
    /// the joints follow it through the inverse Jacobian. Where the Jacobian cannot be inverted
    /// or a joint would pass its speed limit, the arm stops instead (as the controller's own
    /// checks would).
    fn speedl(&mut self, velocity_m_s: &Vector3<f64>, dt: f64) {
        let jacobian = self.kin.jacobian(&self.q);
        let now = jacobian * Vector6::from_row_slice(&self.qd);
        let step = contract::REFLEX_RETREAT_ACCEL_M_S2 * dt;
        let towards = |current: Vector3<f64>, wanted: Vector3<f64>| {
            let change = wanted - current;
            current + change * (step / change.norm().max(step))
        };
        let linear = towards(now.fixed_rows::<3>(0).into(), *velocity_m_s);
        let angular = towards(now.fixed_rows::<3>(3).into(), Vector3::zeros());
        let twist = Vector6::new(
            linear.x, linear.y, linear.z, angular.x, angular.y, angular.z,
        );
        let limits = *self.kin.limits();
        let qd = jacobian.lu().solve(&twist).filter(|qd| {
            qd.iter()
                .zip(&limits)
                .all(|(v, l)| v.is_finite() && v.abs() <= l.velocity_rad_s)
        });
        match qd {
            Some(qd) => {
                for i in 0..6 {
                    self.qd[i] = qd[i] * self.speed_slider;
                    self.q[i] += self.qd[i] * dt;
                }
            }
            None => {
                self.motion = Motion::Stopping {
                    decel_rad_s2: contract::STOP_DECEL_RAD_S2,
                };
            }
        }
    }

    fn update_sensors(&mut self) {
        self.tcp_pose = self.kin.fk(&self.q);
        self.tcp_speed = self.kin.jacobian(&self.q) * Vector6::from_row_slice(&self.qd);
        let v = Vector3::new(self.tcp_speed[0], self.tcp_speed[1], self.tcp_speed[2]);
        let c = self.env.contact(&self.tcp_pose, &v, self.time_s);
        let finite = c
            .force_n
            .iter()
            .chain(c.torque_n_m.iter())
            .all(|x| x.is_finite());
        self.raw_wrench = if finite {
            Vector6::new(
                c.force_n.x,
                c.force_n.y,
                c.force_n.z,
                c.torque_n_m.x,
                c.torque_n_m.y,
                c.torque_n_m.z,
            )
        } else {
            Vector6::zeros()
        };
    }

    fn arm_model(&self) -> ArmModel<'_> {
        ArmModel {
            kin: &self.kin,
            payload: self.payload,
        }
    }

    /// Joint torques, momentum, elbow and flange motion and the supply current from the
    /// current state and accelerations.
    fn update_effort(&mut self) {
        let model = self.arm_model();
        let powered = self.robot_mode == robot_mode::RUNNING;
        let (torque, target_torque) = if powered {
            (
                model.torques(&self.q, &self.derived.qdd, &self.raw_wrench),
                model.torques(&self.target_q, &self.derived.target_qdd, &Vector6::zeros()),
            )
        } else {
            // Brakes hold the arm; the motors carry nothing.
            ([0.0; 6], [0.0; 6])
        };
        let momentum = model.momentum(&self.q, &self.qd);
        let elbow = self.kin.link_frames(&self.q)[3].translation.vector;
        let elbow_velocity = model.point_velocity(&self.q, &self.qd, &elbow, 1);
        let flange = self.kin.flange(&self.q).translation.vector;
        let flange_speed = model.point_velocity(&self.q, &self.qd, &flange, 5);
        self.derived.power_w = torque.iter().zip(&self.qd).map(|(t, v)| t * v).sum();
        self.derived.torque = torque;
        self.derived.target_torque = target_torque;
        self.derived.momentum = momentum;
        self.derived.elbow_position = elbow;
        self.derived.elbow_velocity = elbow_velocity;
        self.flange_speed = flange_speed;
        self.derived.robot_current_a = if self.robot_mode >= robot_mode::IDLE {
            IDLE_ROBOT_CURRENT_A + self.derived.power_w.max(0.0) / variables::SUPPLY_V
        } else {
            0.0
        };
    }

    /// Motor currents for joint torques, A.
    fn currents(&self, torque: &Joints) -> Joints {
        std::array::from_fn(|i| torque[i] / TORQUE_PER_AMPERE[i])
    }

    /// What the tool flange's accelerometer reads, flange frame, m/s²: its acceleration less
    /// gravity (at rest, 9.81 m/s² pointing up).
    fn tool_accelerometer(&self) -> Vector3<f64> {
        let r = self.kin.flange(&self.q).rotation;
        r.inverse() * (self.derived.flange_acceleration + Vector3::new(0.0, 0.0, GRAVITY_M_S2))
    }

    /// Payload inertia about its centre of gravity, flange frame, kg·m²
    /// (Ixx, Iyy, Izz, Ixy, Ixz, Iyz): a thin rod from the flange to the probe face.
    fn payload_inertia(&self) -> [f64; 6] {
        let axis = self.kin.flange_to_tcp().translation.vector;
        let length = axis.norm();
        let u = axis / length.max(1e-12);
        let i = self.payload.mass_kg * length * length / 12.0
            * (nalgebra::Matrix3::identity() - u * u.transpose());
        [
            i[(0, 0)],
            i[(1, 1)],
            i[(2, 2)],
            i[(0, 1)],
            i[(0, 2)],
            i[(1, 2)],
        ]
    }

    /// Joint mode of every joint (and the tool): 253 RUNNING, 255 IDLE (brakes), 239 POWER_OFF.
    fn joint_mode(&self) -> i32 {
        match self.robot_mode {
            robot_mode::RUNNING => 253,
            robot_mode::IDLE => 255,
            _ => 239,
        }
    }

    /// Speed scaling: 1 in normal safety mode, 0 stopped.
    fn speed_scaling(&self) -> f64 {
        if self.safety_mode == safety_mode::NORMAL {
            1.0
        } else {
            0.0
        }
    }

    /// Voltage of the arm's supply and joints: 48 V powered, 0 V powered off.
    fn arm_voltage(&self) -> f64 {
        if self.robot_mode >= robot_mode::IDLE {
            variables::SUPPLY_V
        } else {
            0.0
        }
    }

    fn runtime_state(&self) -> u32 {
        if self.program.is_some() {
            runtime_state::PLAYING
        } else {
            runtime_state::STOPPED
        }
    }

    /// Bit 0 power on, bit 1 program running.
    fn robot_status_bits(&self) -> u32 {
        u32::from(self.robot_mode >= robot_mode::IDLE) | (u32::from(self.program.is_some()) << 1)
    }

    /// Bit 0 normal, bit 2 protective stop, bit 10 stopped due to safety.
    fn safety_status_bits(&self) -> u32 {
        match self.safety_mode {
            safety_mode::NORMAL => 1,
            safety_mode::PROTECTIVE_STOP => (1 << 2) | (1 << 10),
            _ => 1 << 10,
        }
    }

    /// Advance one 2 ms cycle.
    pub fn step(&mut self) {
        let dt = self.cfg.cycle_s();
        let (prev_qd, prev_target_qd, prev_flange_speed) =
            (self.qd, self.target_qd, self.flange_speed);
        if self.robot_mode == robot_mode::RUNNING && self.safety_mode == safety_mode::NORMAL {
            self.run_program();
        }
        let limits = *self.kin.limits();
        let acc = self.cfg.joint_acceleration_rad_s2;
        let prev_target = self.target_q;
        match self.motion {
            Motion::Hold => {
                self.qd = [0.0; 6];
                self.target_q = self.q;
            }
            Motion::Servo { target } => {
                let lookahead = self.cfg.servo_lookahead_s;
                for i in 0..6 {
                    let feedforward = (target[i] - prev_target[i]) / dt;
                    let wanted = (feedforward + (target[i] - self.q[i]) / lookahead)
                        .clamp(-limits[i].velocity_rad_s, limits[i].velocity_rad_s)
                        * self.speed_slider;
                    self.qd[i] += (wanted - self.qd[i]).clamp(-acc * dt, acc * dt);
                    self.q[i] += self.qd[i] * dt;
                }
                self.target_q = target;
            }
            Motion::Speedl { velocity_m_s } => {
                self.speedl(&velocity_m_s, dt);
                self.target_q = self.q;
            }
            Motion::Stopping { decel_rad_s2 } => {
                let speed = self.qd.iter().map(|v| v.abs()).fold(0.0, f64::max);
                if speed <= decel_rad_s2 * dt {
                    self.qd = [0.0; 6];
                    self.motion = Motion::Hold;
                } else {
                    // Scale all joints together so the path is kept while braking.
                    let scale = (speed - decel_rad_s2 * dt) / speed;
                    for i in 0..6 {
                        self.qd[i] *= scale;
                        self.q[i] += self.qd[i] * dt;
                    }
                }
                self.target_q = self.q;
            }
        }
        for ((qd, q), prev) in self
            .target_qd
            .iter_mut()
            .zip(&self.target_q)
            .zip(&prev_target)
        {
            *qd = (q - prev) / dt;
        }
        self.time_s = (self.cycle + 1) as f64 * dt;
        self.cycle += 1;
        self.update_sensors();
        for i in 0..6 {
            self.derived.qdd[i] = (self.qd[i] - prev_qd[i]) / dt;
            self.derived.target_qdd[i] = (self.target_qd[i] - prev_target_qd[i]) / dt;
        }
        self.update_effort();
        self.derived.flange_acceleration = (self.flange_speed - prev_flange_speed) / dt;
        self.derived.energy_j += variables::SUPPLY_V * self.derived.robot_current_a * dt;
        self.derived.braking_j += (-self.derived.power_w).max(0.0) * dt;
        let force = Vector3::new(self.raw_wrench[0], self.raw_wrench[1], self.raw_wrench[2]).norm();
        if force > self.cfg.protective_force_n {
            self.protective_stop(format!(
                "TCP force {force:.1} N above the {:.1} N limit",
                self.cfg.protective_force_n
            ));
        }
        if !self.kin.within_limits(&self.q, 0.0) {
            self.protective_stop("joint position limit".into());
        }
    }
}
