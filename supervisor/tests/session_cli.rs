//! `usvla demo`, `usvla eval` and `usvla run` as a user runs them.

use std::process::Command;

fn usvla(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn the_demo_reaches_the_view_and_its_log_verifies_and_replays() {
    let dir = scratch("demo");
    let out = dir.join("logs");
    let (code, stdout, stderr) = usvla(&["demo", "--out", out.to_str().unwrap()]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    assert!(stdout.contains("success              yes"), "{stdout}");
    assert!(
        stdout.contains("verified: chain, signatures, completeness"),
        "{stdout}"
    );
    let log = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("an MCAP file");
    // The log holds patient images: the directory and the file are its owner's alone.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&out), 0o700);
        assert_eq!(mode(&log), 0o600);
    }
    let (code, stdout, _) = usvla(&["audit", "verify", log.to_str().unwrap()]);
    assert_eq!(code, 0, "{stdout}");
    let verified: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(
        verified["public_key_fingerprint"]
            .as_str()
            .is_some_and(|f| f.starts_with("SHA256:")),
        "{stdout}"
    );
    let (code, stdout, _) = usvla(&["audit", "replay", log.to_str().unwrap()]);
    assert_eq!(code, 0, "{stdout}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["mismatches"].as_array().unwrap().len(), 0);
    assert!(report["ticks_replayed"].as_u64().unwrap() > 100);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_demo_and_eval_options_are_one_line_errors() {
    let mut cases = vec![
        vec!["demo", "--task", "9"],
        vec!["demo", "--subject", "alice"],
        vec!["demo", "--policy", "nonsense"],
        vec!["eval", "--policy", "hold", "--tasks", "0"],
        vec!["eval", "--policy", "hold", "--trials", "0"],
        vec!["run", "--config", "/nonexistent/session.toml"],
    ];
    if !cfg!(feature = "rerun") {
        // Without the Rerun SDK there is no live view: refused before anything starts.
        cases.push(vec!["demo", "--rerun-connect", "127.0.0.1:9876"]);
    }
    for args in cases {
        let (code, _, stderr) = usvla(&args);
        assert_eq!(code, 2, "{args:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
    }
}

#[test]
fn eval_writes_json_a_table_and_a_plot() {
    let dir = scratch("eval");
    let json = dir.join("eval.json");
    let (code, stdout, stderr) = usvla(&[
        "eval",
        "--policy",
        "expert",
        "--tasks",
        "1,4",
        "--subjects",
        "heldout-22.9",
        "--trials",
        "1",
        "--out",
        json.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(results["trials"].as_array().unwrap().len(), 2);
    let table = std::fs::read_to_string(json.with_extension("md")).unwrap();
    assert!(table.starts_with("| Policy |"), "{table}");
    // The plot has its title, axis labels, tick labels and a legend entry per task drawn.
    let file = std::fs::File::open(json.with_extension("png")).unwrap();
    let mut png = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .unwrap();
    let mut pixels = vec![0; png.output_buffer_size().unwrap()];
    let info = png.next_frame(&mut pixels).unwrap();
    let (w, h) = (info.width as usize, info.height as usize);
    let count = |xs: std::ops::Range<usize>, ys: std::ops::Range<usize>, rgb: [u8; 3]| {
        ys.flat_map(|y| xs.clone().map(move |x| (x, y)))
            .filter(|&(x, y)| pixels[(y * w + x) * 3..(y * w + x) * 3 + 3] == rgb)
            .count()
    };
    let black = [0, 0, 0];
    assert!(count(0..w, 0..30, black) > 200, "title");
    assert!(count(0..w, h - 30..h, black) > 200, "x-axis label");
    assert!(count(0..30, 0..h, black) > 200, "y-axis label");
    assert!(count(30..90, 30..h - 30, black) > 100, "y tick labels");
    assert!(count(0..w, h - 60..h - 30, black) > 100, "x tick labels");
    for task in [1, 4] {
        let colour = supervisor::plot::PALETTE[task - 1];
        assert!(
            count(w - 260..w, 30..h / 2, colour) > 20,
            "task {task} in the legend"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_record_and_dataset_export_options_are_one_line_errors() {
    let dir = scratch("record-bad");
    let out = dir.join("ds");
    let out_s = out.to_str().unwrap();
    let one_line = |args: &[&str], wanted: &str| {
        let (code, stdout, stderr) = usvla(args);
        assert_eq!(code, 2, "{args:?}: {stdout}{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
        assert!(stderr.contains(wanted), "{args:?}: {stderr}");
    };
    one_line(
        &["record", "--out", out_s, "--subjects", "heldout-18.1"],
        "held-out",
    );
    one_line(&["record", "--out", out_s, "--tasks", "9"], "--tasks");
    one_line(
        &["record", "--out", out_s, "--start-poses", "8"],
        "--start-poses",
    );
    one_line(&["record", "--out", dir.to_str().unwrap()], "exists");
    let missing = dir.join("missing.mcap");
    one_line(
        &[
            "audit",
            "export",
            missing.to_str().unwrap(),
            "--lerobot",
            out_s,
        ],
        "missing.mcap",
    );
    one_line(
        &[
            "audit",
            "export",
            missing.to_str().unwrap(),
            missing.to_str().unwrap(),
            "--rerun",
            out_s,
        ],
        "exactly one file",
    );
    assert!(!out.exists(), "no dataset left by a refused command");
    assert!(!dir.join("ds.partial").exists(), "nor a half-made one");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_sensor_and_dry_run_options_are_one_line_errors() {
    let dir = scratch("sensors-bad");
    let write = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path.to_str().unwrap().to_string()
    };
    let one_line = |args: &[&str], wanted: &str| {
        let (code, stdout, stderr) = usvla(args);
        assert_eq!(code, 2, "{args:?}: {stdout}{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
        assert!(stderr.contains(wanted), "{args:?}: {stderr}");
    };
    let sim = write("sim.toml", "[sensors]\nsource = \"sim\"\n");
    let empty = write("empty.toml", "[sensors]\nsource = \"openigtlink\"\n");
    let one = write(
        "one.toml",
        "[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"127.0.0.1:9\"\ndevice = \"US\"\n",
    );
    let tcp_one = write(
        "tcp-one.toml",
        "[robot]\nconnect = \"tcp\"\n[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"127.0.0.1:9\"\ndevice = \"US\"\n",
    );
    one_line(
        &["sensors", "check", "--config", "/nonexistent.toml"],
        "cannot read",
    );
    one_line(
        &["sensors", "check", "--config", &sim],
        "only OpenIGTLink streams",
    );
    one_line(
        &["sensors", "check", "--config", &empty],
        "no `[sensors.*]` stream",
    );
    one_line(
        &["sensors", "check", "--config", &one, "--seconds", "0"],
        "--seconds",
    );
    one_line(&["run", "--config", &one, "--dry-run"], "robot.connect");
    one_line(
        &["run", "--config", &tcp_one, "--dry-run"],
        "sensors.side_camera",
    );
    one_line(&["twin", "serve", "--igtl", "0"], "--igtl needs --session");
    // A stream nobody serves: the check runs, reports it and exits 1 (not 2: the input was fine).
    let (code, stdout, stderr) = usvla(&["sensors", "check", "--config", &one, "--seconds", "0.3"]);
    assert_eq!(code, 1, "{stdout}{stderr}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["ok"], false);
    assert_eq!(report["streams"][0]["frames"], 0);
    assert_eq!(report["streams"][0]["connected"], false);
    let _ = std::fs::remove_dir_all(&dir);
}
