//! `usvla sim ...`: virtual-patient tools.

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use sim::{ImageRenderer, Subject, Task, TaskId, VirtualPatient};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Virtual-patient subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Write PNGs of the ultrasound, side, side-depth and wrist images at the task's target pose
    /// (pressed to 7.5 N) and at its first start pose.
    Render {
        /// Subject: heldout-18.1, heldout-22.9, heldout-26.0, train-<seed> or train-<seed>-bmi<bmi>.
        #[arg(long)]
        subject: String,
        /// Task number 1-5.
        #[arg(long)]
        task: String,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Robot time of the images, s (sets the breathing phase).
        #[arg(long, default_value_t = 0.0)]
        time: f64,
    },
}

/// Runs a `sim` subcommand.
pub fn run(command: SimCommand) -> Result<()> {
    match command {
        SimCommand::Render {
            subject,
            task,
            out,
            time,
        } => render(&subject, &task, &out, time),
    }
}

fn render(subject: &str, task: &str, out: &Path, time_s: f64) -> Result<()> {
    if !time_s.is_finite() {
        bail!("--time must be a finite number of seconds");
    }
    let subject = Subject::from_name(subject)?;
    let id = TaskId::parse(task)?;
    let patient = VirtualPatient::new(subject);
    let task = Task::new(id, &patient);
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut renderer = ImageRenderer::new(&patient);
    let target = task.target_in_base(&patient, time_s);
    let pressed = patient
        .press_to_force(&target, time_s, 7.5)
        .context("the target pose cannot reach 7.5 N")?;
    let start = task.start_poses(&patient)[0];
    let mut written = Vec::new();
    for (name, pose) in [("target", pressed), ("start", start)] {
        let images = renderer.render(&patient, &pose, time_s);
        let contact = patient.contact_detail(&pose, &nalgebra::Vector3::zeros(), time_s);
        for (suffix, image) in [
            ("ultrasound", &images.ultrasound),
            ("side", &images.side),
            ("wrist", &images.wrist),
        ] {
            let path = out.join(format!("{name}_{suffix}.png"));
            write_png(
                &path,
                image.width,
                image.height,
                image.channels,
                8,
                &image.data,
            )?;
            written.push(path);
        }
        let depth_mm: Vec<u8> = images
            .side_depth
            .depth_m
            .iter()
            .flat_map(|d| ((d * 1000.0).round().clamp(0.0, 65535.0) as u16).to_be_bytes())
            .collect();
        let path = out.join(format!("{name}_side_depth_mm.png"));
        write_png(
            &path,
            images.side_depth.width,
            images.side_depth.height,
            1,
            16,
            &depth_mm,
        )?;
        written.push(path);
        let error = task.plane_error(&patient, &pose, time_s);
        eprintln!(
            "{name}: axial force {:.2} N, plane offset {:.1} mm, angle {:.1} deg",
            contact.axial_force_n,
            error.position_m() * 1000.0,
            error.angle_rad.to_degrees()
        );
    }
    let summary = serde_json::json!({
        "subject": patient.subject.name,
        "bmi": patient.subject.bmi,
        "task": id.number(),
        "instruction": id.instruction(),
        "files": written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    });
    println!("{summary}");
    Ok(())
}

fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
    bits: u8,
    data: &[u8],
) -> Result<()> {
    let file = File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    encoder.set_color(if channels == 3 {
        png::ColorType::Rgb
    } else {
        png::ColorType::Grayscale
    });
    encoder.set_depth(if bits == 16 {
        png::BitDepth::Sixteen
    } else {
        png::BitDepth::Eight
    });
    let mut writer = encoder.write_header()?;
    writer.write_image_data(data)?;
    writer.finish()?;
    Ok(())
}
