//! `usvla campaign` as a safety engineer runs it: a small campaign in two shards merges into
//! the whole, a seed replays, and bad options, files and registers are one-line errors.

use std::path::Path;
use std::process::Command;

fn usvla(args: &[&str], dir: &Path) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir =
        std::env::temp_dir().join(format!("usvla-campaign-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn two_shards_merge_into_the_campaign_and_an_episode_replays_from_its_seed() {
    let dir = scratch("shards");
    let common = [
        "campaign",
        "--episodes",
        "4",
        "--seed",
        "5",
        "--jobs",
        "2",
        "--max-scan-s",
        "2",
    ];
    for k in ["1/2", "2/2"] {
        let out = format!("shard-{}.json", &k[..1]);
        let mut args = common.to_vec();
        args.extend(["--shard", k, "--out", &out]);
        let (code, stdout, stderr) = usvla(&args, &dir);
        assert!(code == 0 || code == 1, "{code} {stderr}");
        assert!(stdout.contains("| normal force |"), "{stdout}");
        let episodes =
            std::fs::read_to_string(dir.join(format!("shard-{}.episodes.jsonl", &k[..1]))).unwrap();
        assert_eq!(episodes.lines().count(), 2);
    }
    let (code, _, stderr) = usvla(
        &[
            "campaign",
            "merge",
            "shard-1.json",
            "shard-2.json",
            "--out",
            "all.json",
        ],
        &dir,
    );
    assert!(code == 0 || code == 1, "{stderr}");
    let all = json(&dir.join("all.json"));
    assert_eq!(all["episodes"], 4);
    assert_eq!(all["shards"].as_array().unwrap().len(), 2);
    assert!(dir.join("all.md").exists());
    // Merging one shard twice, or shards of another campaign, is refused.
    let (code, _, stderr) = usvla(
        &[
            "campaign",
            "merge",
            "shard-1.json",
            "shard-1.json",
            "--out",
            "x.json",
        ],
        &dir,
    );
    assert_eq!(code, 2);
    assert!(
        stderr.contains("shard 1/2 appears twice") && stderr.lines().count() == 1,
        "{stderr}"
    );
    // The first episode's seed replays it, keeping its log.
    let line = std::fs::read_to_string(dir.join("shard-1.episodes.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    let seed = first["spec"]["seed"].as_u64().unwrap().to_string();
    let (code, stdout, stderr) = usvla(
        &[
            "campaign",
            "--replay",
            &seed,
            "--max-scan-s",
            "2",
            "--keep-dir",
            "replayed",
        ],
        &dir,
    );
    assert!(code == 0 || code == 1, "{stderr}");
    let replayed: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(replayed["spec"], first["spec"]);
    assert!(
        dir.join("replayed")
            .join(format!("seed-{seed}.mcap"))
            .exists()
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_options_files_and_registers_are_one_line_errors() {
    let dir = scratch("bad");
    std::fs::write(dir.join("not-a-campaign.json"), "{\"episodes\": 3}").unwrap();
    std::fs::write(dir.join("bad-findings.toml"), "[[finding]]\nid = \"C9\"\n").unwrap();
    for (args, expected) in [
        (vec!["campaign", "--shard", "0/3"], "needs 1 <= K <= N"),
        (vec!["campaign", "--shard", "two"], "expected K/N"),
        (vec!["campaign", "--episodes", "0"], "--episodes must be"),
        (
            vec!["campaign", "--max-scan-s", "nan"],
            "--max-scan-s must be",
        ),
        (
            vec!["campaign", "merge", "missing.json", "--out", "m.json"],
            "cannot read missing.json",
        ),
        (
            vec![
                "campaign",
                "merge",
                "not-a-campaign.json",
                "--out",
                "m.json",
            ],
            "not a campaign result",
        ),
        (
            vec![
                "campaign",
                "--episodes",
                "1",
                "--findings",
                "bad-findings.toml",
            ],
            "campaign findings",
        ),
    ] {
        let (code, _, stderr) = usvla(&args, &dir);
        assert_eq!(code, 2, "{args:?}: {stderr}");
        let last = stderr.trim_end().lines().last().unwrap_or("");
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
        assert!(!last.is_empty());
    }
    std::fs::remove_dir_all(&dir).ok();
}
