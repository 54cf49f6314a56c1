//! Preflight and the pre-scan survey of a session: the checks before the arm moves, the depth
//! views, the skin model and its confidence map, and the refusal of a scan whose contact region
//! has no bounded skin normal.

use super::*;

impl Run {
    /// The checks before the arm moves. Each result is logged; the first failure is returned.
    pub(super) fn preflight(&mut self) -> Result<(), String> {
        let s = self.latest.clone().ok_or("no robot state")?;
        self.log_text(
            2,
            format!(
                "preflight robot: robot_mode {} safety_mode {} program {:?} contract {} runtime {}",
                s.robot_mode, s.safety_mode, s.program_status, s.contract_version, s.runtime_state
            ),
        );
        if s.robot_mode != robot_mode::RUNNING {
            return Err(format!("robot mode {} is not RUNNING", s.robot_mode));
        }
        if s.safety_mode != safety_mode::NORMAL {
            return Err(format!("safety mode {} is not NORMAL", s.safety_mode));
        }
        self.log_text(
            2,
            format!(
                "preflight safety configuration: not readable over RTDE; driver reflex {} N, \
                 filter hard maximum {} N, limits {}",
                self.config.robot.reflex_force_n,
                self.limits.force.hard_max_n,
                self.filter.limits_hash()
            ),
        );
        self.driver
            .zero_ft(Duration::from_secs(5))
            .map_err(|e| format!("F/T zeroing: {e}"))?;
        self.log_text(2, "preflight F/T sensor zeroed".into());
        self.writer
            .health()
            .map_err(|e| format!("audit writer: {e}"))?;
        let config_text = toml::to_string(&self.config).map_err(|e| format!("config hash: {e}"))?;
        let config_hash = hex(&Sha256::digest(config_text.as_bytes()));
        self.log_text(
            2,
            format!(
                "preflight hashes: config sha256 {config_hash}, limits sha256 {}",
                self.filter.limits_hash()
            ),
        );
        let s = self
            .wait_state(self.now_s())
            .map_err(|e| format!("robot: {e}"))?;
        let tcp = s.tcp_pose;
        let frames = self
            .sensors()
            .frames(&tcp, s.timestamp_s)
            .map_err(|e| e.to_string())?;
        let age = s.timestamp_s - frames.ultrasound_time_s;
        if age > self.limits.timing.stale_ultrasound_s {
            return Err(format!("ultrasound frame is {age:.3} s old"));
        }
        self.log_text(
            2,
            format!("preflight sensors fresh: {}", self.sensors().describe()),
        );
        // Policy health: one inference on the current observation, validated, then a reset.
        let observation = self.observation(self.tick, &s, None);
        self.worker
            .request(observation)
            .map_err(|e| format!("policy: {e}"))?;
        // The first inference may warm a model up: at least 5 s either way.
        let health_wait_s = if self.lock_step {
            self.config.policy.lock_step_wait_s
        } else {
            self.limits.timing.chunk_deadline_s
        }
        .max(5.0);
        let reply = self
            .worker
            .wait(Duration::from_secs_f64(health_wait_s))
            .map_err(|e| format!("policy: {e}"))?
            .ok_or("policy did not answer the health check in time")?;
        self.log_plugin_output(reply.output);
        let chunk = reply
            .result
            .map_err(|e| format!("policy health check: {e}"))?
            .ok_or("policy health check returned no chunk")?;
        self.output_check()
            .check(&chunk, &self.state_row(&s.tcp_pose))
            .map_err(|e| format!("policy health check chunk: {e}"))?;
        self.worker
            .reset(Duration::from_secs(5))
            .map_err(|e| format!("policy reset: {e}"))?
            .map_err(|e| format!("policy reset: {e}"))?;
        let info = self.worker.info().clone();
        self.log_text(
            2,
            format!(
                "preflight policy healthy: {} {} ({} rows, {:?}/{:?}, {:.1} ms)",
                info.name,
                info.version,
                info.chunk_length,
                info.convention.space,
                info.convention.rotation,
                reply.wall_s * 1e3
            ),
        );
        let distance = (tcp.translation.vector - self.scan_pose.translation.vector).norm();
        if distance > 0.3 {
            return Err(format!(
                "the arm is {distance:.2} m from the scan pose: jog it within 0.3 m first"
            ));
        }
        // Body surface from the side depth camera and the wrist camera where the arm stands;
        // the survey adds the wrist camera's other viewpoints.
        let views = vec![
            self.skin_view(DepthView::Side, &s)?,
            self.skin_view(DepthView::Wrist, &s)?,
        ];
        let skin = self.register(&views).map_err(|e| e.to_string())?;
        let view_tilt_max =
            (self.limits.orientation.tilt_max_deg - SURVEY_TILT_MARGIN_DEG).to_radians();
        let waypoints = survey::waypoints(
            &self.scan_pose,
            &self.config.survey.offsets_m,
            self.config.survey.clearance_m,
            view_tilt_max,
            &skin,
        );
        self.skin = Some(skin);
        self.survey = Some(SurveyProgress {
            waypoints,
            next: 0,
            views,
        });
        Ok(())
    }

    /// The sensors, shared with the capture thread (which uses them only in the scan).
    fn sensors(&self) -> std::sync::MutexGuard<'_, Box<dyn Sensors>> {
        self.sensors.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The skin points of one depth view with the arm at the state `s` (its links and the probe
    /// masked out).
    pub(super) fn skin_view(
        &mut self,
        view: DepthView,
        s: &RobotState,
    ) -> Result<Vec<[f64; 3]>, String> {
        let depth = self
            .sensors()
            .depth(view, &s.tcp_pose, s.timestamp_s)
            .map_err(|e| e.to_string())?;
        let geometry = hw_ur7e::geometry::ArmGeometry::shared().map_err(|e| e.to_string())?;
        let mask = ArmMask::new(
            &self.kin,
            geometry,
            s.q,
            ARM_MASK_MARGIN_M,
            PROBE_MASK_RADIUS_M,
        );
        let region = self.region.scaled(FIT_REGION_SCALE);
        skin_points(&depth, &region, Some(&mask), view.min_upward_normal())
            .map_err(|e| e.to_string())
    }

    /// The skin model from every view so far.
    pub(super) fn register(
        &self,
        views: &[Vec<[f64; 3]>],
    ) -> Result<SkinModel, crate::registration::RegistrationError> {
        let v = &self.config.survey;
        let budget = NormalErrorBudget {
            calibration_rad: v.calibration_deg.to_radians(),
            breathing_rad: v.breathing_deg.to_radians(),
            depth_noise_m: v.depth_noise_m,
        };
        SkinModel::register(
            views,
            self.region.scaled(FIT_REGION_SCALE),
            &self.region,
            SURFACE_SPACING_M,
            &budget,
        )
    }

    /// At a survey viewpoint: take the wrist camera's view, and after the last one fuse them
    /// all, report, and check that the approach target's contact region has a bounded normal.
    /// An error refuses the scan.
    pub(super) fn survey_viewpoint_reached(&mut self, r: &Reading) -> Result<(), String> {
        let view = self.skin_view(DepthView::Wrist, &r.robot)?;
        let Some(progress) = self.survey.as_mut() else {
            return Ok(());
        };
        progress.views.push(view);
        progress.next += 1;
        if progress.next < progress.waypoints.len() {
            return Ok(());
        }
        self.finish_survey()
    }

    /// Fuses every view, reports the registration (against the twin's true skin where there is
    /// one), turns the approach target into the tightened tilt cone, and refuses a target whose
    /// contact region has cells without a bounded normal.
    pub(super) fn finish_survey(&mut self) -> Result<(), String> {
        let progress = self.survey.take().ok_or("no survey under way")?;
        let skin = self.register(&progress.views).map_err(|e| e.to_string())?;
        let t = self.now_s();
        let target = skin.estimate(&self.scan_pose);
        let radius = self.config.survey.required_radius_m;
        let normals = &skin.normals;
        let mut bounds: Vec<f64> = normals
            .cells()
            .filter_map(|(_, c)| c.map(|c| c.error_rad.to_degrees()))
            .collect();
        bounds.sort_by(f64::total_cmp);
        let mut registration = RegistrationReport {
            views: progress.views.len(),
            normal_coverage: normals.coverage(),
            target_coverage: normals.coverage_within(target.point.x, target.point.y, radius),
            normal_bound_median_deg: bounds.get(bounds.len() / 2).copied().unwrap_or(f64::NAN),
            normal_bound_max_deg: bounds.last().copied().unwrap_or(f64::NAN),
            normal_error_max_deg: None,
            normal_bound_misses: None,
            points_used: skin.surface.points_used,
            points_rejected: skin.surface.points_rejected,
            coverage: skin.surface.coverage(),
            rms_residual_mm: skin.surface.rms_residual_m * 1e3,
            rms_error_mm: None,
            max_error_mm: None,
        };
        if let Some(truth) = &self.truth {
            let (rms, max) = crate::registration::height_error(&self.region, |x, y| {
                Some(skin.height_at(x, y) - truth.skin_height(x, y, t)?)
            });
            registration.rms_error_mm = Some(rms * 1e3);
            registration.max_error_mm = Some(max * 1e3);
            let (worst, misses) = survey::error_against_truth(normals, &self.region, |x, y| {
                truth.skin_normal(x, y, t)
            });
            registration.normal_error_max_deg = Some(worst.to_degrees());
            registration.normal_bound_misses = Some(misses);
        }
        self.log_text(
            2,
            format!(
                "survey: {} views, {} points ({} rejected), residual {:.2} mm; bounded normals \
                 on {:.0}% of the region and {:.0}% within {:.0} mm of the target, bound median \
                 {:.1} deg; against the twin's skin {}",
                registration.views,
                registration.points_used,
                registration.points_rejected,
                registration.rms_residual_mm,
                registration.normal_coverage * 100.0,
                registration.target_coverage * 100.0,
                radius * 1e3,
                registration.normal_bound_median_deg,
                match (
                    registration.rms_error_mm,
                    registration.normal_error_max_deg,
                    registration.normal_bound_misses
                ) {
                    (Some(r), Some(n), Some(m)) => format!(
                        "height rms {r:.2} mm, normal error max {n:.1} deg, {m} cells outside \
                 their bound"
                    ),
                    _ => "not known (real patient)".into(),
                }
            ),
        );
        let covered = registration.target_coverage;
        self.report.registration = Some(registration);
        if covered < 1.0 {
            return Err(format!(
                "the skin normal is unknown on {:.0}% of the contact region within {:.0} mm of \
                 the approach target: survey it from more viewpoints (`survey.offsets_m`)",
                (1.0 - covered) * 100.0,
                radius * 1e3
            ));
        }
        self.bring_scan_pose_into_tilt_cone(&target);
        self.skin = Some(skin);
        Ok(())
    }

    /// An approach target outside the tilt cone of the registered skin, tightened by the
    /// normal's error bound, could never be reached (the filter holds the probe on the cone's
    /// edge): turn it inside, by [`SCAN_POSE_TILT_MARGIN_DEG`], and log by how much. Where the
    /// supervisor descends first, turn it to within [`CONTACT_TILT_DEG`] of the normal, or as
    /// near it as the arm reaches clear of its singular angles
    /// ([`Self::reachable_clear_of_singularities`]).
    pub(super) fn bring_scan_pose_into_tilt_cone(&mut self, target: &NormalEstimate) {
        let NormalBound::Within { error_rad, .. } = target.bound else {
            return;
        };
        let inward = -target.normal;
        let cone_rad = (self.limits.orientation.tilt_max_deg - SCAN_POSE_TILT_MARGIN_DEG)
            .to_radians()
            - error_rad;
        let (turned, why) = if self.config.task.descend_before_scan {
            let contact_rad = CONTACT_TILT_DEG.to_radians();
            let turned = motion::least_admitted_tilt(
                &self.scan_pose,
                &inward,
                contact_rad,
                cone_rad.max(contact_rad),
                |pose| self.reachable_clear_of_singularities(pose),
            );
            let near = turned.is_some_and(|t| probe_axis(&t).angle(&inward) <= contact_rad + 1e-9);
            let why = if near {
                "the supervisor's descent to the scanning force starts near the normal".to_string()
            } else {
                format!(
                    "the supervisor's descent starts as near the normal as the arm reaches with \
                     its elbow and wrist {:.2} rad from singular",
                    SINGULAR_CLEARANCE_FACTOR * self.limits.joints.singularity_margin_rad
                )
            };
            (turned, why)
        } else {
            (
                motion::within_tilt(&self.scan_pose, &inward, cone_rad),
                format!(
                    "the cone less the normal's bound of {:.1} deg",
                    error_rad.to_degrees()
                ),
            )
        };
        if let Some(turned) = turned {
            let tilt = probe_axis(&self.scan_pose).angle(&inward).to_degrees();
            self.log_text(
                2,
                format!(
                    "preflight approach target: {tilt:.1} deg from the registered skin normal, \
                     turned by {:.1} deg to {:.1} deg ({why})",
                    turned
                        .rotation
                        .angle_to(&self.scan_pose.rotation)
                        .to_degrees(),
                    probe_axis(&turned).angle(&inward).to_degrees(),
                ),
            );
            self.scan_pose = turned;
        }
    }

    /// Whether the arm reaches `pose` (the inverse kinematics nearest its joints now) with its
    /// elbow and wrist 2 on the bands they are on now and [`SINGULAR_CLEARANCE_FACTOR`] times
    /// the filter's singularity margin inside them, so that the filter's singularity rows do
    /// not bind at the approach target. Without a robot state it admits every pose.
    fn reachable_clear_of_singularities(&self, pose: &Isometry3<f64>) -> bool {
        let Some(now) = &self.latest else {
            return true;
        };
        let clearance = SINGULAR_CLEARANCE_FACTOR * self.limits.joints.singularity_margin_rad;
        self.kin.ik(pose, &now.q).is_ok_and(|q| {
            safety_qp::SINGULAR_JOINTS.iter().all(|&joint| {
                let (low, high) = safety_qp::singularity_band(now.q[joint], clearance);
                (low..=high).contains(&q[joint])
            })
        })
    }
}
