//! Parity with the `lerobot` pi0.5 implementation: golden files written once by
//! `reference/make_golden.py` (tiny dimensions, random weights, f32 CPU), compared here
//! without Python.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use usvla_net::checkpoint::{Loader, RandomInit};
use usvla_net::nn::{Init, Source};
use usvla_net::{NetConfig, NetError, NetInputs, UsvlaNet};

fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name)
}

/// Backbone tensors from the reference; the ultrasound branch (absent there) drawn at random.
struct ReferencePlusUltrasound {
    reference: Loader,
    ours: RandomInit,
}

impl Source for ReferencePlusUltrasound {
    fn tensor(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor, NetError> {
        if ["usfm.", "us_proj.", "fusion."]
            .iter()
            .any(|p| name.starts_with(p))
        {
            self.ours.tensor(name, shape, init)
        } else {
            self.reference.tensor(name, shape, init)
        }
    }

    fn device(&self) -> &Device {
        self.reference.device()
    }

    fn dtype(&self) -> DType {
        self.reference.dtype()
    }
}

fn max_abs_err(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn tiny_pi05_matches_lerobot_within_1e_4() {
    let dev = Device::Cpu;
    let config =
        NetConfig::from_json(&std::fs::read_to_string(golden("config.json")).unwrap()).unwrap();
    let weights = std::fs::read(golden("model.safetensors")).unwrap();
    let mut src = ReferencePlusUltrasound {
        reference: Loader::from_bytes(&weights, &dev, DType::F32).unwrap(),
        ours: RandomInit::new(1, &dev, DType::F32),
    };
    let net = UsvlaNet::new(&config, &mut src, Init::Zeros).unwrap();
    assert_eq!(src.reference.unused(), 0, "every reference tensor is used");
    let io: HashMap<String, Tensor> =
        candle_core::safetensors::load(golden("inputs.safetensors"), &dev).unwrap();
    let u8s = |k: &str| io[k].to_vec1::<u8>().unwrap();
    let inputs = NetInputs {
        images: vec![
            io["image_0_u8"]
                .to_dtype(DType::F32)
                .unwrap()
                .affine(2.0 / 255.0, -1.0)
                .unwrap(),
            Tensor::full(-1f32, (3, 224, 224), &dev).unwrap(),
        ],
        image_valid: u8s("image_valid").iter().map(|&v| v == 1).collect(),
        tokens: io["tokens"]
            .to_vec1::<i64>()
            .unwrap()
            .iter()
            .map(|&t| t as u32)
            .collect(),
        token_valid: u8s("token_valid").iter().map(|&v| v == 1).collect(),
        ultrasound: Some(Tensor::zeros((3, 224, 224), DType::F32, &dev).unwrap()),
    };
    let noise = &io["noise"];
    let v = net.velocity(&inputs, noise, 1.0, false).unwrap();
    let err_v = max_abs_err(&v, &io["expected_velocity_t1"]);
    let actions = net.sample_actions(&inputs, noise, false).unwrap();
    let err = max_abs_err(&actions, &io["expected_actions"]);
    let scale = io["expected_actions"]
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    eprintln!("velocity err {err_v:e}, actions err {err:e} (|max| {scale})");
    assert!(err_v <= 1e-4, "velocity at t = 1 differs by {err_v}");
    assert!(err <= 1e-4, "actions differ by {err}");
    assert!(scale > 0.1, "the golden actions are not trivial");
    // The zero-initialised fusion projection leaves the reference actions unchanged.
    let fused = net.sample_actions(&inputs, noise, true).unwrap();
    assert_eq!(max_abs_err(&fused, &actions), 0.0);
}
