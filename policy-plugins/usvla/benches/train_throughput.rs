//! Training samples per second of `usvla_net::train::Trainer` at the `small` widths without
//! the ultrasound branch (pi0.5 alone: two 64 px cameras, a 32-token prompt, a 50 x 32 chunk,
//! 8 query heads of 16 as lerobot requires), beside lerobot's pi0.5 at the same dimensions and
//! thread count where `USVLA_REFERENCE_PYTHON` names a Python with `lerobot[pi]` 0.6.1
//! (`reference/train_bench.py`), and their ratio.
//!
//! `cargo bench -p usvla-net --bench train_throughput`; `TRAIN_BENCH_BATCH` (16) and
//! `TRAIN_BENCH_STEPS` (10) size it. Both sides use 2 threads.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use usvla_net::NetConfig;
use usvla_net::model::NetInputs;
use usvla_net::train::{AdamWConfig, RunSettings, TrainSample, Trainer};

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn uniform(rng: &mut ChaCha8Rng, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
}

fn config() -> NetConfig {
    let mut c = NetConfig::small();
    for g in [&mut c.prefix, &mut c.expert] {
        g.heads = 8;
        g.head_dim = 16;
    }
    c.name = "small-8-heads".into();
    c
}

fn ours(batch: usize, steps: usize) -> f64 {
    let c = config();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let side = c.vision.image_size;
    let samples: Vec<TrainSample> = (0..batch)
        .map(|_| TrainSample {
            inputs: NetInputs {
                images: (0..2)
                    .map(|_| uniform(&mut rng, &[3, side, side]))
                    .collect(),
                image_valid: vec![true; 2],
                tokens: (0..c.max_token_len)
                    .map(|_| rng.random_range(0..c.vocab_size as u32))
                    .collect(),
                token_valid: vec![true; c.max_token_len],
                ultrasound: None,
            },
            actions: uniform(&mut rng, &[c.chunk_length, c.max_action_dim]),
            action_valid: vec![true; c.chunk_length],
        })
        .collect();
    let settings = RunSettings {
        seed: 0,
        use_fusion: false,
        optimiser: AdamWConfig::default(),
        workers: 2,
        shift_px: 0,
    };
    let mut trainer = Trainer::new(&c, settings, &Device::Cpu, DType::F32).expect("trainer");
    trainer.step(&samples).expect("warm-up step");
    let start = Instant::now();
    for _ in 0..steps {
        trainer.step(&samples).expect("step");
    }
    (steps * batch) as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    if let Some(mut rerun) = usvla_net::train::single_threaded_pool_command().expect("exe") {
        let status = rerun.status().expect("re-run the bench");
        std::process::exit(status.code().unwrap_or(1));
    }
    let batch = env_or("TRAIN_BENCH_BATCH", 16);
    let steps = env_or("TRAIN_BENCH_STEPS", 10);
    let ours = ours(batch, steps);
    println!("usvla-net trainer: {ours:.2} samples/s (batch {batch}, {steps} steps, 2 workers)");
    let Some(python) = std::env::var_os("USVLA_REFERENCE_PYTHON") else {
        println!("set USVLA_REFERENCE_PYTHON to a Python with lerobot[pi] 0.6.1 for the ratio");
        return;
    };
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/reference/train_bench.py");
    let output = std::process::Command::new(python)
        .args([
            script,
            "--batch",
            &batch.to_string(),
            "--steps",
            &steps.to_string(),
        ])
        .args(["--threads", "2"])
        .output()
        .expect("run the reference");
    let text = String::from_utf8_lossy(&output.stdout);
    let reference: Option<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find_map(|v| v["samples_per_s"].as_f64());
    match reference {
        Some(theirs) => println!(
            "lerobot pi0.5 (PyTorch): {theirs:.2} samples/s; ours over PyTorch: {:.2}",
            ours / theirs
        ),
        None => println!(
            "the reference failed: {}",
            String::from_utf8_lossy(&output.stderr)
        ),
    }
}
