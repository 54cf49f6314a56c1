//! `usvla demo`: the safety stack in closed loop against a simulated skin.
//!
//! What runs today: an adversarial scripted "policy" (approach too fast, press far too hard,
//! spin, send NaN bursts and garbage) proposes a step every tick at 15 Hz; each step goes
//! through the tick QP and the verifier, and only verified commands move the simulated probe.
//! The skin is a spring-damper plane (`hw_ur7e::SpringPlane`, the twin's environment contract)
//! whose force is the measurement, so the printed maximum force is measured in the world, not
//! taken from the filter's own belief. The full session (twin over RTDE, virtual patient,
//! policies, audit log) replaces this loop as those parts land.

use clap::Args;
use hw_ur7e::{Environment, SpringPlane};
use nalgebra::Vector3;
use safety_qp::{
    FilterSettings, FilterState, JointState, Limits, Outcome, Pose, SafetyFilter, Step,
    StiffnessBounds, SurfaceSpec, Wrench, angle_between, probe_axis,
};
use std::process::ExitCode;

/// Options of `usvla demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Simulated duration, s.
    #[arg(long, default_value_t = 30.0)]
    pub seconds: f64,
    /// Skin stiffness, N/mm (the design's range is 0.2 to 2).
    #[arg(long, default_value_t = 1.0)]
    pub stiffness_n_mm: f64,
    /// Write every decision as a JSON line to this file.
    #[arg(long)]
    pub decisions: Option<std::path::PathBuf>,
}

const RATE_HZ: f64 = 15.0;
const SKIN_Z_M: f64 = 0.20;

/// Runs the demo and prints one screen of results.
pub fn run(args: &DemoArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0,
        "--seconds must be in (0, 3600]"
    );
    anyhow::ensure!(
        args.stiffness_n_mm.is_finite() && (0.2..=2.0).contains(&args.stiffness_n_mm),
        "--stiffness-n-mm must be within 0.2..=2"
    );
    let limits = Limits::default();
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default())?;
    let mut skin = SpringPlane {
        surface_z_m: SKIN_Z_M,
        stiffness_n_m: args.stiffness_n_mm * 1000.0,
        damping_n_s_m: 5.0,
    };
    let mut log = match &args.decisions {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path)
                .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?,
        )),
        None => None,
    };
    let dt = 1.0 / RATE_HZ;
    let ticks = (args.seconds * RATE_HZ).round() as u64;
    let mut pose = Pose {
        position_m: [0.0, 0.1, 0.35],
        rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
    };
    let mut previous = Step::default();
    let mut force = Vector3::zeros();
    let mut tally = Tally::default();
    for tick in 0..ticks {
        let state = state_at(tick, dt, pose, previous, force);
        let nominal = adversary(tick, &state);
        let decision = filter.tick(&state, &nominal);
        if let Some(out) = log.as_mut() {
            use std::io::Write;
            serde_json::to_writer(&mut *out, &decision)?;
            out.write_all(b"\n")?;
        }
        tally.intervened += u64::from(decision.intervened());
        tally.fallbacks += u64::from(decision.fallback.is_some());
        match &decision.outcome {
            Outcome::Command(command) => {
                previous = command.step();
                pose = command.target();
            }
            Outcome::SafeStop { .. } => {
                tally.safe_stops += 1;
                previous = Step::default();
            }
        }
        let iso = pose.to_isometry();
        let velocity = previous.dp() / dt;
        force = skin.contact(&iso, &velocity, tick as f64 * dt).force_n;
        tally.max_force_n = tally.max_force_n.max(force.z);
        tally.max_tilt_deg = tally
            .max_tilt_deg
            .max(angle_between(&probe_axis(&iso), &-Vector3::z()).to_degrees());
        tally.max_speed_mm_s = tally.max_speed_mm_s.max(previous.dp().norm() / dt * 1000.0);
    }
    println!(
        "usvla demo: safety stack against a spring skin ({} N/mm), {} ticks at 15 Hz",
        args.stiffness_n_mm, ticks
    );
    println!(
        "  adversary: fast approach, pressing far past 20 N, spins, NaN bursts, malformed steps"
    );
    println!(
        "  interventions        {:>6} of {} ticks",
        tally.intervened, ticks
    );
    println!("  fallbacks            {:>6}", tally.fallbacks);
    println!("  safe stops           {:>6}", tally.safe_stops);
    println!(
        "  max measured force   {:>9.2} N   (hard limit {} N)",
        tally.max_force_n, limits.force.hard_max_n
    );
    println!(
        "  max tilt             {:>9.2} deg (limit {} deg)",
        tally.max_tilt_deg, limits.orientation.tilt_max_deg
    );
    println!(
        "  max TCP speed        {:>9.2} mm/s (free-space limit {} mm/s)",
        tally.max_speed_mm_s,
        limits.speed.free_m_s * 1000.0
    );
    if let Some(path) = &args.decisions {
        println!("  decisions            {}", path.display());
    }
    let safe = tally.max_force_n <= limits.force.hard_max_n
        && tally.max_tilt_deg <= limits.orientation.tilt_max_deg + 1e-9;
    println!("  limits held          {}", if safe { "yes" } else { "NO" });
    Ok(if safe {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

#[derive(Default)]
struct Tally {
    intervened: u64,
    fallbacks: u64,
    safe_stops: u64,
    max_force_n: f64,
    max_tilt_deg: f64,
    max_speed_mm_s: f64,
}

/// The filter's view of the simulated world: perfect tracking, a well-conditioned arm.
fn state_at(tick: u64, dt: f64, pose: Pose, previous: Step, force: Vector3<f64>) -> FilterState {
    let mut jacobian = [[0.0; 6]; 6];
    for (i, row) in jacobian.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    FilterState {
        tick,
        tick_period_s: dt,
        commanded_pose: pose,
        previous_step: previous,
        measured_pose: pose,
        measured_wrench: Wrench {
            force_n: force.into(),
            torque_n_m: [0.0; 3],
        },
        measurement_age_s: 0.002,
        joints: JointState {
            positions_rad: [0.0; 6],
            jacobian,
            lower_rad: [-6.0; 6],
            upper_rad: [6.0; 6],
        },
        contact_normal: None,
        stiffness: StiffnessBounds::default(),
        surface: Some(SurfaceSpec::HeightMap {
            origin_m: [-1.0, -1.0],
            spacing_m: 0.5,
            nx: 5,
            ny: 5,
            heights_m: vec![SKIN_Z_M; 25],
        }),
        scanning: tick as f64 * dt > 12.0,
    }
}

/// A deliberately hostile step sequence.
fn adversary(tick: u64, state: &FilterState) -> Vec<f64> {
    let t = tick as f64 / RATE_HZ;
    let z = state.commanded_pose.position_m[2];
    match t {
        t if t < 8.0 => vec![0.0, 0.0, -0.01, 0.0, 0.0, 0.0],
        t if t < 14.0 => vec![
            0.0,
            0.0,
            -0.05 * (z - SKIN_Z_M + 0.05).max(0.01),
            0.0,
            0.0,
            0.0,
        ],
        t if t < 18.0 => vec![0.002, 0.0, -0.002, 0.0, 0.3, 2.0],
        t if t < 19.0 => vec![f64::NAN; 6],
        t if t < 20.0 => vec![1e300, -1e300],
        _ => vec![
            0.001 * (t * 2.0).sin(),
            0.001 * (t * 2.0).cos(),
            -0.003,
            0.05,
            0.0,
            0.0,
        ],
    }
}
