//! The simulated scene of a session: the subject on the bed, the task, the protocol's start
//! pose and a ready pose above it where a twin starts the arm.

use crate::config::SessionConfig;
use crate::registration::Region;
use hw_ur7e::{ProbeTool, Ur7e};
use nalgebra::{Isometry3, Translation3};
use sim::{Subject, Task, TaskId, VirtualPatient};

/// Why a scene cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("scene: {0}")]
pub struct SceneError(pub String);

/// Everything simulated about a session.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The patient on the bed.
    pub patient: VirtualPatient,
    /// The task.
    pub task: Task,
    /// The protocol start pose the approach goes to (base frame).
    pub start_pose: Isometry3<f64>,
    /// The pose the arm waits at before the approach (start pose raised).
    pub ready_pose: Isometry3<f64>,
    /// Joints of the ready pose.
    pub ready_q_rad: [f64; 6],
    /// The region registered as body surface.
    pub region: Region,
}

impl Scene {
    /// The scene a config describes (`[sensors]` subject and breathing, `[task]`, and
    /// `robot.ready_height_m`).
    pub fn from_config(config: &SessionConfig, tool: &ProbeTool) -> Result<Self, SceneError> {
        let subject =
            Subject::from_name(&config.sensors.subject).map_err(|e| SceneError(e.to_string()))?;
        let id = TaskId::from_number(config.task.task).map_err(|e| SceneError(e.to_string()))?;
        let mut patient = VirtualPatient::new(subject);
        patient.breathing_enabled = config.sensors.breathing;
        let task = Task::new(id, &patient);
        let start_pose = *task
            .start_poses(&patient)
            .get(config.task.start_pose)
            .ok_or_else(|| SceneError(format!("no start pose {}", config.task.start_pose)))?;
        let ready_pose = Translation3::new(0.0, 0.0, config.robot.ready_height_m) * start_pose;
        let kin = Ur7e::with_probe(tool);
        let home = ur7e_twin::TwinConfig::default().initial_q_rad;
        let ready_q_rad = kin
            .ik_elbow_up(&ready_pose, &home)
            .map_err(|e| SceneError(format!("ready pose unreachable: {e}")))?;
        let t = start_pose.translation.vector;
        Ok(Self {
            patient,
            task,
            start_pose,
            ready_pose,
            ready_q_rad,
            region: Region {
                centre_m: [t.x, t.y],
                half_extent_m: config.task.region_half_extent_m,
            },
        })
    }
}
