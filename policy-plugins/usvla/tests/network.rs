//! The tiny network end to end: shapes, determinism, the fusion wiring, checkpoint round trip
//! and load errors.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use policy_api::{Image, Observation, Policy};
use usvla_net::checkpoint::{
    CheckpointFiles, Loader, MANIFEST_FILE, Manifest, RandomInit, WEIGHTS_FILE, safetensors_bytes,
    sha256_hex,
};
use usvla_net::nn::{Init, WEIGHT};
use usvla_net::{
    InitOptions, NetConfig, NetError, UsfmVariant, UsvlaNet, UsvlaPolicy, init_checkpoint,
};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-net-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn image(h: usize, w: usize, seed: u32) -> Image {
    let data = (0..h * w * 3)
        .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 24) as u8)
        .collect();
    Image::new(h, w, 3, data).unwrap()
}

fn flat(h: usize, w: usize, value: u8) -> Image {
    Image::new(h, w, 3, vec![value; h * w * 3]).unwrap()
}

fn observation() -> Observation {
    Observation {
        tick: 7,
        robot_time_s: 0.5,
        prompt: "Acquire the left kidney long-axis view".into(),
        state: vec![0.45, 0.0, 0.25, 3.1, 0.0, 0.0],
        side_camera: Some(image(240, 320, 1)),
        wrist_camera: Some(image(224, 224, 2)),
        ultrasound: Some(image(480, 640, 3)),
        wrench: [0.0; 6],
    }
}

fn checkpoint(name: &str, fusion_out: Init, dtype: DType) -> PathBuf {
    let dir = temp_dir(name);
    init_checkpoint(
        &NetConfig::tiny(),
        &InitOptions {
            seed: 11,
            dtype,
            fusion_out,
        },
        &dir,
    )
    .unwrap();
    dir
}

fn noise(seed: u32) -> Vec<Vec<f32>> {
    (0..50)
        .map(|r| {
            (0..32)
                .map(|c| {
                    let h = ((r * 32 + c) as u32 + seed * 7919).wrapping_mul(2_654_435_761);
                    (h as f32 / u32::MAX as f32) * 2.0 - 1.0
                })
                .collect()
        })
        .collect()
}

fn max_abs_diff(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn inference_gives_fifty_finite_six_dof_rows_deterministically() {
    let dir = checkpoint("shapes", Init::Zeros, DType::F32);
    let mut policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let info = policy.info();
    assert_eq!(info.chunk_length, 50);
    assert_eq!(info.weights_sha256.as_deref().map(str::len), Some(64));
    let obs = observation();
    let first = policy.infer(&obs).unwrap();
    assert_eq!(first.observation_tick, 7);
    assert_eq!(first.actions.len(), 50);
    assert!(
        first
            .actions
            .iter()
            .all(|r| r.len() == 6 && r.iter().all(|v| v.is_finite()))
    );
    let second = policy.infer(&obs).unwrap();
    assert_ne!(first.actions, second.actions, "fresh noise each call");
    policy.reset().unwrap();
    assert_eq!(
        policy.infer(&obs).unwrap().actions,
        first.actions,
        "reset replays the noise"
    );
    let a = policy.infer_with_noise(&obs, &noise(1)).unwrap();
    let b = policy.infer_with_noise(&obs, &noise(1)).unwrap();
    let c = policy.infer_with_noise(&obs, &noise(2)).unwrap();
    assert_eq!(a, b);
    assert!(max_abs_diff(&a, &c) > 1e-4);
    // Missing cameras and ultrasound still infer; a short state does not.
    let mut bare = obs.clone();
    bare.side_camera = None;
    bare.ultrasound = None;
    assert_eq!(policy.infer(&bare).unwrap().actions.len(), 50);
    bare.state.truncate(3);
    assert!(policy.infer(&bare).is_err());
    assert!(policy.infer_with_noise(&obs, &noise(1)[..49]).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_prompt_and_images_reach_the_actions() {
    let dir = checkpoint("inputs", Init::Zeros, DType::F32);
    let policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let obs = observation();
    let base = policy.infer_with_noise(&obs, &noise(3)).unwrap();
    let mut other = obs.clone();
    other.side_camera = None;
    assert!(max_abs_diff(&base, &policy.infer_with_noise(&other, &noise(3)).unwrap()) > 1e-6);
    let mut other = obs.clone();
    other.prompt = "Acquire the abdominal aorta sagittal view".into();
    assert!(max_abs_diff(&base, &policy.infer_with_noise(&other, &noise(3)).unwrap()) > 1e-6);
    let mut other = obs.clone();
    other.state[0] = -0.9;
    assert!(max_abs_diff(&base, &policy.infer_with_noise(&other, &noise(3)).unwrap()) > 1e-6);
    let mut other = obs;
    other.wrist_camera = Some(flat(224, 224, 200));
    assert!(max_abs_diff(&base, &policy.infer_with_noise(&other, &noise(3)).unwrap()) > 1e-6);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn zero_fusion_projection_leaves_actions_unchanged() {
    let obs = observation();
    // Paper initialisation: the ultrasound cannot move the actions.
    let dir = checkpoint("fusion-zero", Init::Zeros, DType::F32);
    let policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let inputs = policy.prepare(&obs).unwrap();
    let n = Tensor::from_vec(noise(4).concat(), (50, 32), &Device::Cpu).unwrap();
    let with = policy.net().sample_actions(&inputs, &n, true).unwrap();
    let without = policy.net().sample_actions(&inputs, &n, false).unwrap();
    assert_eq!(
        with.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        without.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
    std::fs::remove_dir_all(&dir).unwrap();
    // A trained (non-zero) projection: the ultrasound image changes the actions.
    let dir = checkpoint("fusion-live", WEIGHT, DType::F32);
    let policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let base = policy.infer_with_noise(&obs, &noise(4)).unwrap();
    let mut other = obs.clone();
    other.ultrasound = Some(flat(480, 640, 30));
    let moved = policy.infer_with_noise(&other, &noise(4)).unwrap();
    assert!(max_abs_diff(&base, &moved) > 1e-6);
    let inputs = policy.prepare(&obs).unwrap();
    let with = policy.net().sample_actions(&inputs, &n, true).unwrap();
    let without = policy.net().sample_actions(&inputs, &n, false).unwrap();
    let d = (with - without)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d > 1e-6);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn checkpoint_round_trip_reproduces_the_initialised_network() {
    let cfg = NetConfig::tiny();
    let mut init = RandomInit::new(11, &Device::Cpu, DType::F32);
    let direct = UsvlaNet::new(&cfg, &mut init, Init::Zeros).unwrap();
    let count: usize = init.tensors.values().map(|t| t.elem_count()).sum();
    assert_eq!(count, cfg.parameter_counts().total());
    let dir = checkpoint("round-trip", Init::Zeros, DType::F32);
    let files = CheckpointFiles::read(&dir).unwrap();
    assert_eq!(files.config, cfg);
    let policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let inputs = policy.prepare(&observation()).unwrap();
    let n = Tensor::from_vec(noise(5).concat(), (50, 32), &Device::Cpu).unwrap();
    let a = direct.sample_actions(&inputs, &n, true).unwrap();
    let b = policy.net().sample_actions(&inputs, &n, true).unwrap();
    assert_eq!(
        a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        b.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
    // bf16 compute and bf16 storage stay close to f32.
    let f32_actions = policy.infer_with_noise(&observation(), &noise(5)).unwrap();
    let bf16 = UsvlaPolicy::load(&dir, &Device::Cpu, DType::BF16).unwrap();
    let bf16_actions = bf16.infer_with_noise(&observation(), &noise(5)).unwrap();
    let err = max_abs_diff(&f32_actions, &bf16_actions);
    assert!(err < 0.25 && err > 0.0, "bf16 error {err}");
    let dir16 = checkpoint("round-trip-bf16", Init::Zeros, DType::BF16);
    let stored16 = UsvlaPolicy::load(&dir16, &Device::Cpu, DType::F32).unwrap();
    let err = max_abs_diff(
        &f32_actions,
        &stored16
            .infer_with_noise(&observation(), &noise(5))
            .unwrap(),
    );
    assert!(err < 0.25, "bf16 storage error {err}");
    let size = |d: &PathBuf| std::fs::metadata(d.join(WEIGHTS_FILE)).unwrap().len() as f64;
    assert!(
        size(&dir16) < 0.6 * size(&dir),
        "bf16 weights take half the bytes"
    );
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&dir16).unwrap();
}

#[test]
fn parameter_count_matches_the_plain_vit_variant_too() {
    let mut cfg = NetConfig::tiny();
    cfg.usfm.variant = UsfmVariant::Vit;
    let mut init = RandomInit::new(2, &Device::Cpu, DType::F32);
    let net = UsvlaNet::new(&cfg, &mut init, Init::Zeros).unwrap();
    let count: usize = init.tensors.values().map(|t| t.elem_count()).sum();
    assert_eq!(count, cfg.parameter_counts().total());
    assert!(init.tensors.contains_key("usfm.pos_embed"));
    assert!(!init.tensors.contains_key("usfm.blocks.0.gamma_1"));
    let dir = temp_dir("vit");
    let _ = net;
    init_checkpoint(
        &cfg,
        &InitOptions {
            seed: 2,
            dtype: DType::F32,
            fusion_out: WEIGHT,
        },
        &dir,
    )
    .unwrap();
    let policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    assert_eq!(
        policy
            .infer_with_noise(&observation(), &noise(6))
            .unwrap()
            .len(),
        50
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

fn rewrite_weights(
    dir: &std::path::Path,
    edit: impl FnOnce(&mut std::collections::BTreeMap<String, Tensor>),
) {
    let bytes = std::fs::read(dir.join(WEIGHTS_FILE)).unwrap();
    let mut tensors: std::collections::BTreeMap<String, Tensor> =
        candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .unwrap()
            .into_iter()
            .collect();
    edit(&mut tensors);
    let bytes = safetensors_bytes(&tensors, DType::F32).unwrap();
    std::fs::write(dir.join(WEIGHTS_FILE), &bytes).unwrap();
    let mut manifest =
        Manifest::from_json(&std::fs::read_to_string(dir.join(MANIFEST_FILE)).unwrap()).unwrap();
    manifest
        .files
        .insert(WEIGHTS_FILE.into(), sha256_hex(&bytes));
    std::fs::write(dir.join(MANIFEST_FILE), manifest.to_json()).unwrap();
}

#[test]
fn missing_or_misshapen_tensors_and_tampered_files_are_named() {
    let dir = checkpoint("errors", Init::Zeros, DType::F32);
    let name = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
    rewrite_weights(&dir, |t| {
        t.insert(
            name.into(),
            Tensor::zeros((64, 31), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .unwrap();
    assert!(matches!(e, NetError::TensorShape { .. }), "{e}");
    assert_eq!(
        e.to_string(),
        format!("tensor {name} has shape [64, 31], expected [64, 32]")
    );
    rewrite_weights(&dir, |t| {
        t.insert(
            name.into(),
            Tensor::zeros((64, 32), DType::F32, &Device::Cpu).unwrap(),
        );
        t.remove("fusion.out_proj.bias");
    });
    let e = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .unwrap();
    assert_eq!(
        e.to_string(),
        "tensor fusion.out_proj.bias is missing (expected shape [32])"
    );
    // LeRobot's `model.` prefix is accepted.
    let dir2 = checkpoint("prefixed", Init::Zeros, DType::F32);
    rewrite_weights(&dir2, |t| {
        *t = std::mem::take(t)
            .into_iter()
            .map(|(k, v)| (format!("model.{k}"), v))
            .collect();
    });
    assert!(UsvlaPolicy::load(&dir2, &Device::Cpu, DType::F32).is_ok());
    // A file that does not match the manifest.
    std::fs::write(dir2.join("norm_stats.json"), "{}").unwrap();
    let e = UsvlaPolicy::load(&dir2, &Device::Cpu, DType::F32)
        .err()
        .unwrap();
    assert!(e.to_string().contains("SHA-256"), "{e}");
    let e = UsvlaPolicy::load(&temp_dir("absent"), &Device::Cpu, DType::F32)
        .err()
        .unwrap();
    assert!(e.to_string().contains(MANIFEST_FILE), "{e}");
    assert!(Loader::from_bytes(b"garbage", &Device::Cpu, DType::F32).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&dir2).unwrap();
}
