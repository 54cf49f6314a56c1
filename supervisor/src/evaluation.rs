//! The paper's evaluation protocol through the full stack: every (task, subject, trial) is one
//! session (twin in lock-step, safety filter, verifier, audit log), run in parallel over cores.
//! Results go to JSON, a Markdown table laid out like the paper's Table 1, and a PNG plot of
//! the success rate reached by each timestep, per task.

use crate::config::SessionConfig;
use crate::operator::ScriptedOperator;
use crate::plot::{Axis, Figure, PALETTE, PlotError, Series, Style};
use crate::session::ClosestView;
use crate::setup::{PolicyFactory, SetupOptions, prepare};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// What to evaluate.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalPlan {
    /// Policy spec.
    pub policy: String,
    /// Task numbers.
    pub tasks: Vec<u8>,
    /// Subject names.
    pub subjects: Vec<String>,
    /// Trials per task and subject (trial `k` starts from protocol start pose `k mod 8`, seed `k`).
    pub trials: u32,
    /// Keep every session's audit log here (absent: logs are written to a scratch directory and
    /// deleted).
    pub audit_dir: Option<PathBuf>,
    /// Sessions run at once.
    pub parallel: usize,
    /// Longest scan per trial, s (the paper's episode limit).
    pub max_scan_s: f64,
}

/// One trial's outcome.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrialResult {
    /// Task number.
    pub task: u8,
    /// Subject.
    pub subject: String,
    /// Trial index.
    pub trial: u32,
    /// Whether the success test passed.
    pub success: bool,
    /// Scan ticks (15 Hz) to success, or scan ticks run.
    pub timesteps: u64,
    /// Largest true axial force, N.
    pub max_true_force_n: f64,
    /// Ticks the filter changed or replaced the nominal step.
    pub interventions: u64,
    /// Interventions per constraint family (a tick may count under several).
    pub interventions_by_constraint: BTreeMap<String, u64>,
    /// Ticks decided.
    pub ticks: u64,
    /// The scan's tick nearest the view (ground truth; absent when nothing was scored).
    pub closest_view: Option<ClosestView>,
    /// Scan ticks run (the scorer's ticks).
    pub scan_ticks: u64,
    /// Scan ticks with the true force in the scanning band.
    pub scanning_force_ticks: u64,
    /// Faults seen.
    pub faults: Vec<String>,
    /// Why the session ended (the supervisor's report).
    pub end_reason: String,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// The audit log, where kept.
    pub audit_log: Option<PathBuf>,
    /// Why the trial could not run, if it could not.
    pub error: Option<String>,
}

/// Whether a policy spec reads images (only the built-in scripted policies and the expert do
/// not; they run much faster without rendering).
pub fn policy_uses_images(spec: &str) -> bool {
    !(spec == "expert"
        || spec == "hold"
        || spec.starts_with("scripted:")
        || spec.starts_with("adversarial:")
        || spec.starts_with("random:")
        || spec.starts_with("replay:"))
}

/// Runs every trial; `on_done` is called after each (for a progress bar).
pub fn run(
    plan: &EvalPlan,
    factory: PolicyFactory,
    on_done: &(dyn Fn(&TrialResult) + Sync),
) -> Result<Vec<TrialResult>, String> {
    let mut jobs = Vec::new();
    for &task in &plan.tasks {
        for subject in &plan.subjects {
            for trial in 0..plan.trials {
                jobs.push((task, subject.clone(), trial));
            }
        }
    }
    let scratch = match &plan.audit_dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("usvla-eval-{}", std::process::id())),
    };
    audit_logs::create_private_dir(&scratch).map_err(|e| format!("{}: {e}", scratch.display()))?;
    let next = AtomicUsize::new(0);
    let results = Mutex::new(Vec::with_capacity(jobs.len()));
    std::thread::scope(|scope| {
        for _ in 0..plan.parallel.max(1) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some((task, subject, trial)) = jobs.get(i) else {
                        break;
                    };
                    let result = run_trial(plan, factory, *task, subject, *trial, &scratch);
                    on_done(&result);
                    results
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .push((i, result));
                }
            });
        }
    });
    if plan.audit_dir.is_none() {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    let mut results = results.into_inner().unwrap_or_else(|p| p.into_inner());
    results.sort_by_key(|(i, _)| *i);
    Ok(results.into_iter().map(|(_, r)| r).collect())
}

fn run_trial(
    plan: &EvalPlan,
    factory: PolicyFactory,
    task: u8,
    subject: &str,
    trial: u32,
    audit_dir: &Path,
) -> TrialResult {
    let keep = plan.audit_dir.is_some();
    let mut config = trial_config(&plan.policy, task, subject, trial % 8, u64::from(trial));
    config.task.max_scan_s = plan.max_scan_s;
    config.audit.dir = audit_dir.to_path_buf();
    config.audit.images = keep && config.sensors.images_in_observations;
    config.audit.robot_state = keep;
    let name = format!("task{task}-{subject}-trial{trial}.mcap");
    let mut result = run_session(config, factory, &name, trial);
    if !keep {
        result.audit_log = None;
    }
    result
}

/// The session of one protocol trial in the twin (lock-step, scripted operator): task
/// `task` on `subject` from protocol start pose `start_pose`, policy seed `seed`.
pub fn trial_config(
    policy: &str,
    task: u8,
    subject: &str,
    start_pose: u32,
    seed: u64,
) -> SessionConfig {
    let mut config = SessionConfig::default();
    config.task.task = task;
    config.task.start_pose = start_pose as usize;
    config.task.hold_s = 0.0;
    config.sensors.subject = subject.to_string();
    config.sensors.images_in_observations = policy_uses_images(policy);
    config.policy.spec = policy.to_string();
    config.policy.seed = seed;
    config.robot.lock_step = true;
    config.operator.auto_acknowledge_s = Some(0.5);
    config
}

/// Runs one configured session, its audit log named `name` in `config.audit.dir` (replaced
/// if it exists), and scores it.
pub fn run_session(
    config: SessionConfig,
    factory: PolicyFactory,
    name: &str,
    trial: u32,
) -> TrialResult {
    let wall = std::time::Instant::now();
    let task = config.task.task;
    let subject = config.sensors.subject.clone();
    let audit_dir = config.audit.dir.clone();
    let options = SetupOptions {
        audit_file_name: Some(name.to_string()),
        ..SetupOptions::default()
    };
    let mut result = TrialResult {
        task,
        subject,
        trial,
        success: false,
        timesteps: 0,
        max_true_force_n: 0.0,
        interventions: 0,
        interventions_by_constraint: BTreeMap::new(),
        ticks: 0,
        closest_view: None,
        scan_ticks: 0,
        scanning_force_ticks: 0,
        faults: Vec::new(),
        end_reason: String::new(),
        robot_time_s: 0.0,
        wall_s: 0.0,
        audit_log: Some(audit_dir.join(name)),
        error: None,
    };
    let _ = std::fs::remove_file(audit_dir.join(name));
    let outcome = prepare(
        config,
        factory,
        Box::new(ScriptedOperator::new(Some(0.5))),
        &options,
    )
    .map_err(|e| e.to_string())
    .and_then(|prepared| {
        let report = crate::session::run(prepared.parts).map_err(|e| e.to_string());
        if let Some(twin) = prepared.twin {
            twin.shutdown();
        }
        report
    });
    match outcome {
        Ok(report) => {
            result.success = report.success == Some(true);
            result.timesteps = report.success_tick.unwrap_or(report.scan_ticks);
            result.max_true_force_n = report.max_true_force_n.unwrap_or(0.0);
            result.interventions = report.interventions;
            result.interventions_by_constraint = report.interventions_by_constraint.clone();
            result.ticks = report.ticks;
            result.closest_view = report.closest_view;
            result.scan_ticks = report.scan_ticks;
            result.scanning_force_ticks = report.scanning_force_ticks;
            result.faults = report
                .faults
                .iter()
                .map(|f| format!("{}/{}: {}", f.source, f.code, f.message))
                .collect();
            result.robot_time_s = report.robot_time_s;
            result.end_reason = report.end_reason.clone();
        }
        Err(e) => result.error = Some(e),
    }
    result.wall_s = wall.elapsed().as_secs_f64();
    result
}

/// Per-task aggregate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TaskSummary {
    /// Task number.
    pub task: u8,
    /// Trials run.
    pub trials: usize,
    /// Successful trials.
    pub successes: usize,
    /// Success rate in [0, 1].
    pub success_rate: f64,
    /// Mean timesteps of the successful trials (absent: none succeeded).
    pub mean_timesteps: Option<f64>,
    /// Share of all the task's decided ticks at which the filter changed or replaced the
    /// nominal step, in [0, 1].
    pub intervention_rate: f64,
    /// Largest true axial force over the task's trials, N (the twin's contact model).
    pub max_true_force_n: f64,
    /// The constraint family behind the most interventions, and its share of the task's
    /// decided ticks (absent without interventions).
    pub top_constraint: Option<(String, f64)>,
    /// Median over the trials of the nearest view's distance from the plane, mm.
    pub median_closest_distance_mm: Option<f64>,
    /// Median over the trials of the nearest view's angle from the plane, deg.
    pub median_closest_angle_deg: Option<f64>,
    /// Share of all the task's scan ticks with the true force in the scanning band, in [0, 1].
    pub scanning_force_rate: f64,
}

/// The constraint family with the most interventions over `trials` (ties: the first name),
/// and its count over all their decided ticks.
fn top_constraint(trials: &[&TrialResult]) -> Option<(String, f64)> {
    let mut counts: BTreeMap<&str, u64> = BTreeMap::new();
    for (name, n) in trials.iter().flat_map(|r| &r.interventions_by_constraint) {
        *counts.entry(name).or_default() += n;
    }
    let ticks = trials.iter().map(|r| r.ticks).sum::<u64>().max(1) as f64;
    counts
        .into_iter()
        .rev()
        .max_by_key(|(_, n)| *n)
        .map(|(name, n)| (name.to_string(), n as f64 / ticks))
}

/// The median of `values` (the mean of the middle two for an even count); none when empty.
fn median(mut values: Vec<f64>) -> Option<f64> {
    lerobot_dataset::summarize(&mut values).map(|s| s.q50())
}

/// Aggregates per task, in task order.
pub fn summarise(results: &[TrialResult]) -> Vec<TaskSummary> {
    let mut tasks: Vec<u8> = results.iter().map(|r| r.task).collect();
    tasks.sort_unstable();
    tasks.dedup();
    tasks
        .into_iter()
        .map(|task| {
            let of: Vec<&TrialResult> = results.iter().filter(|r| r.task == task).collect();
            let ok: Vec<&&TrialResult> = of.iter().filter(|r| r.success).collect();
            TaskSummary {
                task,
                trials: of.len(),
                successes: ok.len(),
                success_rate: ok.len() as f64 / of.len().max(1) as f64,
                mean_timesteps: (!ok.is_empty())
                    .then(|| ok.iter().map(|r| r.timesteps as f64).sum::<f64>() / ok.len() as f64),
                intervention_rate: of.iter().map(|r| r.interventions).sum::<u64>() as f64
                    / of.iter().map(|r| r.ticks).sum::<u64>().max(1) as f64,
                max_true_force_n: of.iter().map(|r| r.max_true_force_n).fold(0.0, f64::max),
                top_constraint: top_constraint(&of),
                median_closest_distance_mm: median(
                    of.iter()
                        .filter_map(|r| r.closest_view.map(|c| c.distance_mm))
                        .collect(),
                ),
                median_closest_angle_deg: median(
                    of.iter()
                        .filter_map(|r| r.closest_view.map(|c| c.angle_deg))
                        .collect(),
                ),
                scanning_force_rate: of.iter().map(|r| r.scanning_force_ticks).sum::<u64>() as f64
                    / of.iter().map(|r| r.scan_ticks).sum::<u64>().max(1) as f64,
            }
        })
        .collect()
}

/// The Markdown table, laid out like the paper's Table 1: one row per policy, per task the
/// success rate and mean timesteps, then the average.
pub fn markdown_table(policy: &str, results: &[TrialResult]) -> String {
    let summary = summarise(results);
    let mut header = String::from("| Policy |");
    let mut rule = String::from("|---|");
    let mut row = format!("| {policy} |");
    for t in &summary {
        header.push_str(&format!(" Task {} SR | Task {} steps |", t.task, t.task));
        rule.push_str("---:|---:|");
        row.push_str(&format!(
            " {:.1}% | {} |",
            100.0 * t.success_rate,
            t.mean_timesteps
                .map_or_else(|| "-".to_string(), |m| format!("{m:.1}"))
        ));
    }
    let n = summary.len().max(1) as f64;
    let mean_rate = summary.iter().map(|t| t.success_rate).sum::<f64>() / n;
    let steps: Vec<f64> = summary.iter().filter_map(|t| t.mean_timesteps).collect();
    header.push_str(" Avg SR | Avg steps |");
    rule.push_str("---:|---:|");
    row.push_str(&format!(
        " {:.1}% | {} |",
        100.0 * mean_rate,
        if steps.is_empty() {
            "-".into()
        } else {
            format!("{:.1}", steps.iter().sum::<f64>() / steps.len() as f64)
        }
    ));
    let mut safety = String::from(
        "| Task | filter interventions (% of ticks) | most frequent constraint (% of ticks) | peak true force (N) | closest view, median (mm / deg) | ticks at scanning force |\n|---|---:|---:|---:|---:|---:|\n",
    );
    let or_dash = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.1}"));
    for t in &summary {
        safety.push_str(&format!(
            "| {} | {:.1}% | {} | {:.2} | {} / {} | {:.1}% |\n",
            t.task,
            100.0 * t.intervention_rate,
            t.top_constraint.as_ref().map_or_else(
                || "-".to_string(),
                |(name, share)| format!("{name} ({:.1}%)", 100.0 * share)
            ),
            t.max_true_force_n,
            or_dash(t.median_closest_distance_mm),
            or_dash(t.median_closest_angle_deg),
            100.0 * t.scanning_force_rate
        ));
    }
    format!(
        "{header}\n{rule}\n{row}\n\nSR: success rate over {} trials per task (probe within 5 mm and 7 degrees of \
         the target plane at scanning force, held 1 s). Steps: mean 15 Hz timesteps of the \
         successful trials.\n\n{safety}\nInterventions: ticks at which the safety filter changed or \
         replaced the policy's step. Peak true force: the twin's contact model, not the \
         supervisor's estimate. Closest view: per trial the scan tick nearest the view (the larger of \
         distance over 5 mm and angle over 7 degrees), its distance and angle, the median over \
         the trials. Ticks at scanning force: share of scan ticks with the true force in 5-10 N.\n",
        summary.first().map_or(0, |t| t.trials)
    )
}

/// The plot's figure: x the timestep, y the percentage of a task's trials that had succeeded
/// by then; one step curve per task, named with its successes.
pub fn success_figure(results: &[TrialResult]) -> Figure {
    let max_t = results
        .iter()
        .map(|r| r.timesteps)
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    let series = summarise(results)
        .into_iter()
        .map(|summary| {
            let mut times: Vec<f64> = results
                .iter()
                .filter(|r| r.task == summary.task && r.success)
                .map(|r| r.timesteps as f64)
                .collect();
            times.sort_by(f64::total_cmp);
            let n = summary.trials.max(1) as f64;
            let mut points = vec![(0.0, 0.0)];
            points.extend(
                times
                    .iter()
                    .enumerate()
                    .map(|(k, t)| (*t, 100.0 * (k + 1) as f64 / n)),
            );
            points.push((max_t, 100.0 * times.len() as f64 / n));
            Series {
                name: format!(
                    "task {} ({} of {})",
                    summary.task,
                    times.len(),
                    summary.trials
                ),
                colour: PALETTE[(usize::from(summary.task).max(1) - 1) % PALETTE.len()],
                style: Style::Step,
                points,
            }
        })
        .collect();
    Figure {
        title: "Trials succeeded by each timestep, per task".into(),
        x: Axis::new("timestep", "15 Hz ticks").with_range(0.0, max_t),
        y: Axis::new("trials succeeded", "%").with_range(0.0, 100.0),
        series,
        limits: Vec::new(),
    }
}

/// Size of the PNG plot, px.
pub const PLOT_SIZE: (u32, u32) = (960, 560);

/// Writes [`success_figure`] as a PNG of [`PLOT_SIZE`].
pub fn plot_png(results: &[TrialResult], path: &Path) -> Result<(), PlotError> {
    success_figure(results).write_png(path, PLOT_SIZE.0, PLOT_SIZE.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(task: u8, success: bool, timesteps: u64) -> TrialResult {
        TrialResult {
            task,
            subject: "s".into(),
            trial: 0,
            success,
            timesteps,
            max_true_force_n: 0.0,
            interventions: 0,
            interventions_by_constraint: BTreeMap::new(),
            ticks: 0,
            closest_view: None,
            scan_ticks: timesteps,
            scanning_force_ticks: 0,
            faults: vec![],
            end_reason: String::new(),
            robot_time_s: 0.0,
            wall_s: 0.0,
            audit_log: None,
            error: None,
        }
    }

    #[test]
    fn the_table_has_rates_and_mean_steps_of_successes() {
        let mut r = vec![
            result(1, true, 100),
            result(1, true, 200),
            result(1, false, 900),
            result(2, false, 900),
        ];
        for (i, trial) in r.iter_mut().enumerate() {
            trial.ticks = 100;
            trial.interventions = [10, 20, 0, 0][i];
            trial.max_true_force_n = [3.0, 12.5, 8.0, 0.0][i];
            trial.scanning_force_ticks = [50, 100, 450, 0][i];
            trial.interventions_by_constraint = [
                vec![("speed", 6), ("orientation", 10)],
                vec![("speed", 20)],
                vec![],
                vec![],
            ][i]
                .iter()
                .map(|(name, n)| (name.to_string(), *n))
                .collect();
            trial.closest_view = [Some((3.0, 2.0)), Some((1.0, 9.0)), Some((8.0, 4.0)), None][i]
                .map(|(distance_mm, angle_deg)| ClosestView {
                    tolerance_multiple: 0.0,
                    distance_mm,
                    angle_deg,
                    force_n: 6.0,
                });
        }
        let s = summarise(&r);
        assert_eq!(s[0].successes, 2);
        assert_eq!(s[0].mean_timesteps, Some(150.0));
        assert_eq!(s[1].mean_timesteps, None);
        let table = markdown_table("expert", &r);
        assert!(
            table.contains("| expert | 66.7% | 150.0 | 0.0% | - | 33.3% | 150.0 |"),
            "{table}"
        );
        // Task 1: 30 of 300 ticks changed, a peak of 12.5 N in its second trial.
        // Its closest views: medians of 3, 1, 8 mm and 2, 9, 4 degrees; 600 of its 1,200
        // scan ticks at scanning force. Task 2 scored nothing.
        assert!(
            table.contains("| 1 | 10.0% | speed (8.7%) | 12.50 | 3.0 / 4.0 | 50.0% |"),
            "{table}"
        );
        assert!(
            table.contains("| 2 | 0.0% | - | 0.00 | - / - | 0.0% |"),
            "{table}"
        );
    }

    #[test]
    fn the_plot_has_a_title_labelled_axes_and_a_legend_entry_per_task() {
        let results = [
            result(1, true, 100),
            result(1, false, 300),
            result(4, true, 300),
        ];
        let figure = success_figure(&results);
        assert_eq!(figure.x.title(), "timestep (15 Hz ticks)");
        assert_eq!(figure.y.title(), "trials succeeded (%)");
        let names: Vec<&str> = figure.series.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["task 1 (1 of 2)", "task 4 (1 of 1)"]);
        assert_eq!(figure.series[0].points.last(), Some(&(300.0, 50.0)));
        let dir = std::env::temp_dir().join(format!("usvla-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("plot.png");
        plot_png(&results, &path).unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut pixels).unwrap();
        assert_eq!((info.width, info.height), PLOT_SIZE);
        let w = info.width as usize;
        let at = |x: usize, y: usize| {
            [
                pixels[(y * w + x) * 3],
                pixels[(y * w + x) * 3 + 1],
                pixels[(y * w + x) * 3 + 2],
            ]
        };
        let count = |xs: std::ops::Range<usize>, ys: std::ops::Range<usize>, c: [u8; 3]| {
            ys.flat_map(|y| xs.clone().map(move |x| (x, y)))
                .filter(|&(x, y)| at(x, y) == c)
                .count()
        };
        let (w, h) = (PLOT_SIZE.0 as usize, PLOT_SIZE.1 as usize);
        // Title band, x-axis label band, y-axis label band: black glyphs.
        assert!(count(0..w, 0..30, [0, 0, 0]) > 200, "title");
        assert!(count(0..w, h - 30..h, [0, 0, 0]) > 200, "x-axis label");
        assert!(count(0..30, 0..h, [0, 0, 0]) > 200, "y-axis label");
        // The legend's swatches in the tasks' colours, right of the curves' end.
        assert!(
            count(w - 260..w, 30..h / 2, PALETTE[0]) > 20,
            "task 1 in the legend"
        );
        assert!(
            count(w - 260..w, 30..h / 2, PALETTE[3]) > 20,
            "task 4 in the legend"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
