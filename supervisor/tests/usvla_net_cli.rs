//! `usvla policy init`, `usvla policy infer` and `usvla policy serve --policy usvla:DIR` as a
//! user runs them, with the in-Rust openpi client on the other end.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use openpi_wire::{ClientConfig, OpenpiClient};
use policy_api::{Image, Observation, Policy};

fn usvla(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn image(h: usize, w: usize, seed: u32) -> Option<Image> {
    let data = (0..h * w * 3)
        .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 24) as u8)
        .collect();
    Image::new(h, w, 3, data).ok()
}

fn observation() -> Observation {
    Observation {
        tick: 4,
        robot_time_s: 0.25,
        prompt: "Acquire the left kidney long-axis view".into(),
        state: vec![0.45, 0.0, 0.25, 3.1, 0.0, 0.0],
        side_camera: image(120, 160, 1),
        wrist_camera: image(224, 224, 2),
        ultrasound: image(480, 640, 3),
        wrench: [0.0; 6],
    }
}

fn init(dir: &Path) {
    let out = dir.to_str().unwrap();
    let (code, stdout, stderr) = usvla(&[
        "policy", "init", "--config", "tiny", "--seed", "3", "--out", out,
    ]);
    assert_eq!(code, 0, "{stderr}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["config"], "tiny");
    for f in [
        "config.json",
        "model.safetensors",
        "norm_stats.json",
        "tokenizer.json",
    ] {
        assert_eq!(
            report["files"][f].as_str().map(str::len),
            Some(64),
            "{report}"
        );
        assert!(dir.join(f).exists());
    }
    assert!(dir.join("manifest.json").exists());
}

#[test]
fn init_then_infer_prints_fifty_actions() {
    let base = temp_dir("infer");
    let ckpt = base.join("ckpt");
    init(&ckpt);
    let obs = base.join("obs.json");
    std::fs::write(&obs, serde_json::to_string(&observation()).unwrap()).unwrap();
    let spec = format!("usvla:{}", ckpt.display());
    let run = |extra: &[&str]| {
        let mut args = vec![
            "policy",
            "infer",
            "--policy",
            &spec,
            "--obs",
            obs.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (code, stdout, stderr) = usvla(&args);
        assert_eq!(code, 0, "{stderr}");
        serde_json::from_str::<serde_json::Value>(&stdout).unwrap()
    };
    let report = run(&[]);
    assert_eq!(
        (report["rows"].as_u64(), report["cols"].as_u64()),
        (Some(50), Some(6))
    );
    assert_eq!(report["observation_tick"], 4);
    assert_eq!(report["actions"].as_array().unwrap().len(), 50);
    assert_eq!(run(&[])["actions"], report["actions"], "seeded noise");
    let noise = base.join("noise.json");
    let rows: Vec<Vec<f32>> = (0..50)
        .map(|r| (0..32).map(|c| ((r + c) % 7) as f32 * 0.3 - 1.0).collect())
        .collect();
    std::fs::write(&noise, serde_json::to_string(&rows).unwrap()).unwrap();
    let a = run(&["--noise", noise.to_str().unwrap()]);
    assert_eq!(
        a["actions"],
        run(&["--noise", noise.to_str().unwrap()])["actions"]
    );
    assert_ne!(a["actions"], report["actions"]);
    // Bad inputs: one-line errors, non-zero exit.
    std::fs::write(&noise, "[[1, 2]]").unwrap();
    let (code, _, stderr) = usvla(&[
        "policy",
        "infer",
        "--policy",
        &spec,
        "--obs",
        obs.to_str().unwrap(),
        "--noise",
        noise.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    std::fs::write(&obs, "{\"tick\": 1}").unwrap();
    let (code, _, stderr) = usvla(&[
        "policy",
        "infer",
        "--policy",
        &spec,
        "--obs",
        obs.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(stderr.contains("observation"), "{stderr}");
    let (code, _, stderr) = usvla(&[
        "policy",
        "infer",
        "--policy",
        "usvla:/nonexistent",
        "--obs",
        obs.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    std::fs::remove_dir_all(&base).unwrap();
}

struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn serve_gives_an_openpi_client_fifty_by_six_actions() {
    let base = temp_dir("serve");
    let ckpt = base.join("ckpt");
    init(&ckpt);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let _server = Child(
        Command::new(env!("CARGO_BIN_EXE_usvla"))
            .args([
                "policy",
                "serve",
                "--policy",
                &format!("usvla:{}", ckpt.display()),
            ])
            .args(["--host", "127.0.0.1", "--port", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut config = ClientConfig::new(&format!("ws://127.0.0.1:{port}")).unwrap();
    config.deadline = Duration::from_secs(30);
    let start = Instant::now();
    let mut client = loop {
        match OpenpiClient::connect(config.clone()) {
            Ok(c) => break c,
            Err(e) if start.elapsed() < Duration::from_secs(60) => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => panic!("server did not come up: {e}"),
        }
    };
    let chunk = client.infer(&observation()).unwrap();
    assert_eq!(chunk.actions.len(), 50);
    assert!(
        chunk
            .actions
            .iter()
            .all(|r| r.len() == 6 && r.iter().all(|v| v.is_finite()))
    );
    std::fs::remove_dir_all(&base).unwrap();
}
