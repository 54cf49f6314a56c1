//! Inference time for one observation (preprocessing and the 10 Euler steps included) of the
//! `tiny` and the `small` configurations (the size `usvla train` ships), and the full
//! configuration's parameter count and bf16 weight memory printed beside them.

#![allow(missing_docs)] // criterion_group! generates an undocumented function.

use candle_core::{DType, Device};
use criterion::{Criterion, criterion_group, criterion_main};
use policy_api::{Image, Observation, Policy};
use usvla_net::nn::Init;
use usvla_net::{InitOptions, NetConfig, UsvlaPolicy, init_checkpoint};

fn image(h: usize, w: usize, seed: u32) -> Option<Image> {
    let data = (0..h * w * 3)
        .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 24) as u8)
        .collect();
    Image::new(h, w, 3, data).ok()
}

fn bench(c: &mut Criterion) {
    let full = NetConfig::full().parameter_counts();
    eprintln!(
        "full config: {} parameters ({:?}), {:.2} GiB of bf16 weights",
        full.total(),
        full,
        full.bf16_bytes() as f64 / (1u64 << 30) as f64
    );
    let obs = Observation {
        tick: 0,
        robot_time_s: 0.0,
        prompt: "Acquire the left kidney long-axis view".into(),
        state: vec![0.45, 0.0, 0.25, 3.1, 0.0, 0.0],
        side_camera: image(224, 224, 1),
        wrist_camera: image(224, 224, 2),
        ultrasound: image(480, 640, 3),
        wrench: [0.0; 6],
    };
    for config in [NetConfig::tiny(), NetConfig::small()] {
        let dir = std::env::temp_dir().join(format!(
            "usvla-net-bench-{}-{}",
            config.name,
            std::process::id()
        ));
        let options = InitOptions {
            seed: 1,
            dtype: DType::F32,
            fusion_out: Init::Zeros,
        };
        init_checkpoint(&config, &options, &dir).expect("init");
        let mut policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).expect("load");
        c.bench_function(&format!("{}_inference_one_observation", config.name), |b| {
            b.iter(|| policy.infer(&obs).expect("infer"))
        });
        let _ = std::fs::remove_dir_all(&dir);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
