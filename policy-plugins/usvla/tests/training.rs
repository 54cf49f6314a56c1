//! Training the network: every parameter learns, the gradients are the true derivatives, an
//! update reaches the forward pass and the saved checkpoint, a resumed run is the unbroken
//! run, one batch can be fitted, and bad steps change nothing.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use usvla_net::checkpoint::{CheckpointFiles, SamplingChange, export, safetensors_bytes};
use usvla_net::config::SamplingConfig;
use usvla_net::model::NetInputs;
use usvla_net::nn::{Init, WEIGHT};
use usvla_net::norm::NormStats;
use usvla_net::tokenize::tiny_tokenizer_json;
use usvla_net::train::{
    AdamW, AdamWConfig, FlowDraw, ParamStore, RunSettings, TrainSample, Trainer,
    flow_matching_loss, shift_image,
};
use usvla_net::{InitOptions, NetConfig, UsvlaNet, UsvlaPolicy, init_checkpoint};

/// The micro preset with three action and state dimensions, so that padding is exercised.
fn micro() -> NetConfig {
    let mut c = NetConfig::micro();
    c.action_dim = 3;
    c.state_dim = 3;
    c.validate().unwrap();
    c
}

fn uniform(rng: &mut ChaCha8Rng, shape: &[usize], dtype: DType) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// A sample with random images, prompt and actions; the last chunk step is padding.
fn sample(c: &NetConfig, seed: u64, dtype: DType) -> TrainSample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let side = c.vision.image_size;
    let images = (0..c.num_cameras)
        .map(|_| uniform(&mut rng, &[3, side, side], dtype))
        .collect();
    let tokens: Vec<u32> = (0..c.max_token_len)
        .map(|_| rng.random_range(0..c.vocab_size as u32))
        .collect();
    let mut token_valid = vec![true; c.max_token_len];
    token_valid[c.max_token_len - 1] = false;
    let us = c.usfm.image_size;
    let mut actions = vec![0f32; c.chunk_length * c.max_action_dim];
    for step in 0..c.chunk_length {
        for d in 0..c.action_dim {
            actions[step * c.max_action_dim + d] = rng.random_range(-1.0..1.0);
        }
    }
    let mut action_valid = vec![true; c.chunk_length];
    action_valid[c.chunk_length - 1] = false;
    TrainSample {
        inputs: NetInputs {
            images,
            image_valid: vec![true; c.num_cameras],
            tokens,
            token_valid,
            ultrasound: Some(uniform(&mut rng, &[3, us, us], dtype)),
        },
        actions: Tensor::from_vec(actions, (c.chunk_length, c.max_action_dim), &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap(),
        action_valid,
    }
}

fn draws(c: &NetConfig, n: usize, seed: u64, dtype: DType) -> Vec<FlowDraw> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| FlowDraw::sample(&mut rng, c, &Device::Cpu, dtype).unwrap())
        .collect()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn settings(seed: u64) -> RunSettings {
    RunSettings {
        seed,
        use_fusion: true,
        optimiser: AdamWConfig {
            warmup_steps: 2,
            decay_steps: 20,
            peak_lr: 1e-2,
            final_lr: 1e-3,
            ..AdamWConfig::default()
        },
        workers: 2,
        shift_px: 2,
    }
}

#[test]
fn every_parameter_receives_a_non_zero_gradient() {
    let c = micro();
    let batch = [sample(&c, 1, DType::F32), sample(&c, 2, DType::F32)];
    let d = draws(&c, 2, 3, DType::F32);
    // With a drawn fusion projection every tensor of every tower is on the loss's path.
    let mut store = ParamStore::fresh(7, &Device::Cpu, DType::F32);
    let net = store.build(&c, WEIGHT).unwrap();
    let grads = flow_matching_loss(&net, &batch, &d, true)
        .unwrap()
        .backward()
        .unwrap();
    let mut silent = Vec::new();
    for (name, var) in store.vars() {
        let largest = grads
            .get(var)
            .map(|g| values(g).iter().fold(0.0f64, |m, v| m.max(v.abs())))
            .unwrap_or(0.0);
        if largest == 0.0 {
            silent.push(name.clone());
        }
    }
    assert!(silent.is_empty(), "no gradient reaches {silent:?}");
    assert!(store.vars().len() > 60, "{} tensors", store.vars().len());

    // With the paper's zero-initialised projection the projection itself still learns,
    // so the ultrasound branch can start from nothing.
    let mut store = ParamStore::fresh(7, &Device::Cpu, DType::F32);
    let net = store.build(&c, Init::Zeros).unwrap();
    let grads = flow_matching_loss(&net, &batch, &d, true)
        .unwrap()
        .backward()
        .unwrap();
    let out = &store.vars()["fusion.out_proj.weight"];
    assert!(values(grads.get(out).unwrap()).iter().any(|v| *v != 0.0));
}

/// Sets element `index` of `var` to `value`.
fn set_element(var: &Var, index: usize, value: f64) {
    let mut v = values(var.as_tensor());
    v[index] = value;
    let t = Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap();
    var.set(&t).unwrap();
}

#[test]
fn gradients_match_central_differences_in_f64_for_every_tensor() {
    let c = micro();
    let batch = [sample(&c, 11, DType::F64)];
    let d = draws(&c, 1, 12, DType::F64);
    let mut store = ParamStore::fresh(13, &Device::Cpu, DType::F64);
    let net = store.build(&c, WEIGHT).unwrap();
    let grads = flow_matching_loss(&net, &batch, &d, true)
        .unwrap()
        .backward()
        .unwrap();
    let analytic: Vec<(String, Var, Vec<f64>)> = store
        .vars()
        .iter()
        .map(|(n, v)| {
            let g = grads
                .get(v)
                .unwrap_or_else(|| panic!("no gradient for {n}"));
            (n.clone(), v.clone(), values(g))
        })
        .collect();
    let loss_at = |store: &mut ParamStore| {
        let net = store.build(&c, WEIGHT).unwrap();
        scalar(&flow_matching_loss(&net, &batch, &d, true).unwrap())
    };
    // A correct backward rule differs from the central difference only by its truncation,
    // h^2 |L'''| / 6, and rounding, about 2e-16 |L| / h (2e-11 here). The truncation falls
    // 100-fold per decade of h (measured worst: 5.0e-6 at h = 1e-4, 7.4e-8 at 1e-5, on a
    // derivative of 3.1, so 2.4e-8 relative). A missing or wrong rule (a dropped term, a
    // stopped path) is off by a sizeable part of the derivative itself. 1e-6 + 1e-4 |g|
    // keeps a 1000-fold margin over the first and catches anything over 0.01 % of the second.
    let h = 1e-5;
    let mut worst = (0.0f64, String::new());
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    for (name, var, g) in &analytic {
        let largest = (0..g.len())
            .max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs()))
            .unwrap();
        for index in [largest, rng.random_range(0..g.len())] {
            let base = values(var.as_tensor())[index];
            set_element(var, index, base + h);
            let up = loss_at(&mut store);
            set_element(var, index, base - h);
            let down = loss_at(&mut store);
            set_element(var, index, base);
            let fd = (up - down) / (2.0 * h);
            let err = (fd - g[index]).abs();
            assert!(
                err <= 1e-6 + 1e-4 * g[index].abs(),
                "{name}[{index}]: backward {} vs central difference {fd}",
                g[index]
            );
            if err > worst.0 {
                worst = (err, format!("{name}[{index}] (g {}, fd {fd})", g[index]));
            }
        }
    }
    eprintln!("largest gradient error {:.2e} at {}", worst.0, worst.1);
}

fn observe(net: &UsvlaNet, s: &TrainSample) -> Vec<f64> {
    let noise = &draws(net.config(), 1, 99, DType::F32)[0].noise;
    values(&net.sample_actions(&s.inputs, noise, true).unwrap())
}

#[test]
fn an_update_reaches_the_forward_pass_and_the_saved_checkpoint_loads_to_the_same_network() {
    let c = micro();
    let batch = [sample(&c, 21, DType::F32), sample(&c, 22, DType::F32)];
    let mut trainer = Trainer::new(&c, settings(5), &Device::Cpu, DType::F32).unwrap();
    let before = observe(&trainer.network().unwrap(), &batch[0]);
    let first = trainer.step(&batch).unwrap();
    assert!(first.loss.is_finite() && first.update.grad_norm > 0.0);
    let after = observe(&trainer.network().unwrap(), &batch[0]);
    assert_ne!(before, after, "the update did not reach the forward pass");

    let dir = temp_dir("reload");
    let stats = NormStats::unit(c.state_dim, c.action_dim).to_json();
    trainer
        .save(&dir, &stats, tiny_tokenizer_json().as_bytes(), &[])
        .unwrap();
    let policy = UsvlaPolicy::load(&dir, &Device::Cpu, DType::F32).unwrap();
    assert_eq!(observe(policy.net(), &batch[0]), after);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_resumed_run_takes_the_steps_of_an_unbroken_one() {
    let c = micro();
    let batch = [sample(&c, 31, DType::F32)];
    let mut unbroken = Trainer::new(&c, settings(8), &Device::Cpu, DType::F32).unwrap();
    let mut broken = Trainer::new(&c, settings(8), &Device::Cpu, DType::F32).unwrap();
    unbroken.step(&batch).unwrap();
    unbroken.step(&batch).unwrap();
    let third = unbroken.step(&batch).unwrap();
    for _ in 0..2 {
        broken.step(&batch).unwrap();
    }
    let dir = temp_dir("resume");
    let stats = NormStats::unit(c.state_dim, c.action_dim).to_json();
    let tokenizer = tiny_tokenizer_json();
    broken
        .save(
            &dir,
            &stats,
            tokenizer.as_bytes(),
            &[("notes.txt", b"kept".to_vec())],
        )
        .unwrap();
    let mut resumed = Trainer::resume(&dir, &Device::Cpu, DType::F32).unwrap();
    assert_eq!(resumed.steps_taken(), 2);
    let last = resumed.step(&batch).unwrap();
    assert_eq!(last, third);
    assert_eq!(
        resumed.store().to_safetensors(DType::F32).unwrap(),
        unbroken.store().to_safetensors(DType::F32).unwrap()
    );

    // A checkpoint without optimiser state is not a training checkpoint.
    let plain = temp_dir("plain");
    init_checkpoint(
        &c,
        &InitOptions {
            seed: 1,
            dtype: DType::F32,
            fusion_out: Init::Zeros,
        },
        &plain,
    )
    .unwrap();
    let err = Trainer::resume(&plain, &Device::Cpu, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("trainer.json is missing"), "{err}");
    let files = CheckpointFiles::read(&dir).unwrap();
    assert!(files.extra.contains_key("optimizer.safetensors"));
    assert_eq!(files.extra["notes.txt"], b"kept");

    // Exported for shipping: no optimiser state, the rest verified, and still a policy.
    let shipped = temp_dir("shipped");
    export(
        &dir,
        &shipped,
        &["optimizer.safetensors", "trainer.json"],
        SamplingChange::default(),
    )
    .unwrap();
    assert!(!shipped.join("optimizer.safetensors").exists());
    assert!(shipped.join("notes.txt").is_file());
    let net = UsvlaPolicy::load(&shipped, &Device::Cpu, DType::F32).unwrap();
    assert_eq!(
        observe(net.net(), &batch[0]),
        observe(&broken.network().unwrap(), &batch[0])
    );
    assert!(Trainer::resume(&shipped, &Device::Cpu, DType::F32).is_err());
    assert!(
        export(&dir, &shipped, &[], SamplingChange::default()).is_err(),
        "an existing directory is refused"
    );
    assert!(
        export(
            &dir,
            &temp_dir("x"),
            &["model.safetensors"],
            SamplingChange::default()
        )
        .is_err()
    );
    // Exported to sample from zero noise, low-passed: the same weights, every draw of noise
    // zero.
    let modal = temp_dir("modal");
    let sampling = SamplingConfig {
        noise_scale: 0.0,
        low_pass_components: 2,
    };
    let change = SamplingChange {
        noise_scale: Some(sampling.noise_scale),
        low_pass_components: Some(sampling.low_pass_components),
    };
    export(&dir, &modal, &[], change).unwrap();
    let mut modal_policy = UsvlaPolicy::load(&modal, &Device::Cpu, DType::F32).unwrap();
    assert_eq!(modal_policy.net().config().sampling, sampling);
    let noise: Vec<f32> = modal_policy
        .draw_noise()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(noise.iter().all(|&z| z == 0.0));
    assert_eq!(
        observe(modal_policy.net(), &batch[0]),
        observe(&broken.network().unwrap(), &batch[0])
    );
    for refused in [
        SamplingChange {
            noise_scale: Some(1.5),
            ..change
        },
        SamplingChange {
            low_pass_components: Some(c.chunk_length + 1),
            ..change
        },
    ] {
        let err = export(&dir, &temp_dir("refused"), &[], refused)
            .unwrap_err()
            .to_string();
        assert!(err.contains("sampling."), "{err}");
        assert!(!temp_dir("refused").exists());
    }
    let _ = std::fs::remove_dir_all(&modal);
    let _ = std::fs::remove_dir_all(&shipped);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&plain);
}

#[test]
fn one_batch_with_fixed_draws_is_fitted() {
    let c = micro();
    let batch = [sample(&c, 41, DType::F32), sample(&c, 42, DType::F32)];
    let d = draws(&c, 2, 43, DType::F32);
    let mut store = ParamStore::fresh(44, &Device::Cpu, DType::F32);
    let mut optimiser = AdamW::new(AdamWConfig {
        peak_lr: 3e-3,
        final_lr: 3e-4,
        warmup_steps: 10,
        decay_steps: 300,
        weight_decay: 0.0,
        ..AdamWConfig::default()
    })
    .unwrap();
    let mut losses = Vec::new();
    for _ in 0..300 {
        let net = store.build(&c, Init::Zeros).unwrap();
        let loss = flow_matching_loss(&net, &batch, &d, true).unwrap();
        losses.push(scalar(&loss));
        optimiser.step(&store, &loss.backward().unwrap()).unwrap();
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    // The target velocity has unit-variance noise in it, so the untrained loss is about 2
    // (noise plus action variance); a fitted batch is a small fraction of that.
    assert!(first > 0.5, "initial loss {first}");
    assert!(last < 0.01 * first, "loss {first} -> {last}");
}

#[test]
fn a_non_finite_batch_is_refused_and_changes_nothing() {
    let c = micro();
    let mut bad = sample(&c, 51, DType::F32);
    let mut actions = values(&bad.actions);
    actions[0] = f64::NAN;
    bad.actions = Tensor::from_vec(actions, bad.actions.dims(), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let mut trainer = Trainer::new(&c, settings(9), &Device::Cpu, DType::F32).unwrap();
    let weights = trainer.store().to_safetensors(DType::F32).unwrap();
    let err = trainer.step(&[bad]).unwrap_err().to_string();
    assert!(err.contains("not applied"), "{err}");
    assert_eq!(trainer.steps_taken(), 0);
    assert_eq!(trainer.store().to_safetensors(DType::F32).unwrap(), weights);

    let mut wrong = sample(&c, 52, DType::F32);
    wrong.action_valid.pop();
    let err = trainer.step(&[wrong]).unwrap_err().to_string();
    assert!(err.contains("validity flags"), "{err}");
    assert!(trainer.step(&[]).is_err());
}

#[test]
fn the_first_adamw_step_moves_each_parameter_by_the_learning_rate_against_its_gradient() {
    // Adam's bias-corrected first step is lr * g / (|g| + eps), whatever the betas: a step of
    // lr against the gradient's sign. Decoupled decay shrinks kernels (rank 2) by lr * wd and
    // leaves vectors alone.
    let w = Tensor::from_vec(vec![0.5f32, -0.25, 1.0, 2.0], (2, 2), &Device::Cpu).unwrap();
    let b = Tensor::from_vec(vec![0.5f32, -0.5], 2, &Device::Cpu).unwrap();
    let tensors = [("w".to_string(), w), ("b".to_string(), b)]
        .into_iter()
        .collect();
    let bytes = safetensors_bytes(&tensors, DType::F32).unwrap();
    let store = ParamStore::from_safetensors(&bytes, &Device::Cpu, DType::F32).unwrap();
    let config = AdamWConfig {
        peak_lr: 0.1,
        final_lr: 0.1,
        warmup_steps: 1,
        decay_steps: 2,
        weight_decay: 0.5,
        max_grad_norm: 100.0,
        ..AdamWConfig::default()
    };
    assert_eq!(config.learning_rate(0), 0.1);
    let mut optimiser = AdamW::new(config).unwrap();
    let coeff_w = Tensor::from_vec(vec![3f32, -2.0, 0.5, -1.0], (2, 2), &Device::Cpu).unwrap();
    let coeff_b = Tensor::from_vec(vec![-4f32, 1.0], 2, &Device::Cpu).unwrap();
    let loss = ((store.vars()["w"].as_tensor() * &coeff_w)
        .unwrap()
        .sum_all()
        .unwrap()
        + (store.vars()["b"].as_tensor() * &coeff_b)
            .unwrap()
            .sum_all()
            .unwrap())
    .unwrap();
    let report = optimiser.step(&store, &loss.backward().unwrap()).unwrap();
    let expected_norm = (9.0f64 + 4.0 + 0.25 + 1.0 + 16.0 + 1.0).sqrt();
    assert!((report.grad_norm - expected_norm).abs() < 1e-6);
    let w_after = values(store.vars()["w"].as_tensor());
    let expected_w = [
        0.5 * 0.95 - 0.1,
        -0.25 * 0.95 + 0.1,
        1.0 * 0.95 - 0.1,
        2.0 * 0.95 + 0.1,
    ];
    let b_after = values(store.vars()["b"].as_tensor());
    let expected_b = [0.5 + 0.1, -0.5 - 0.1];
    for (got, want) in w_after
        .iter()
        .zip(expected_w)
        .chain(b_after.iter().zip(expected_b))
    {
        // f32 weights: 1e-6 covers their rounding at magnitudes up to 2.
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
}

#[test]
fn a_shifted_image_moves_its_pixels_and_repeats_its_edges() {
    // A 1-channel 3x4 image whose pixel (y, x) holds 10 y + x.
    let v: Vec<f32> = (0..3)
        .flat_map(|y| (0..4).map(move |x| (10 * y + x) as f32))
        .collect();
    let image = Tensor::from_vec(v, (1, 3, 4), &Device::Cpu).unwrap();
    let shifted = shift_image(&image, 1, -2).unwrap();
    let rows: Vec<Vec<f32>> = shifted.squeeze(0).unwrap().to_vec2().unwrap();
    // Output (y, x) is input (y + 1, x - 2), clamped to the image.
    for (y, row) in rows.iter().enumerate() {
        for (x, &got) in row.iter().enumerate() {
            let sy = (y as i64 + 1).clamp(0, 2);
            let sx = (x as i64 - 2).clamp(0, 3);
            assert_eq!(got, (10 * sy + sx) as f32, "({y}, {x})");
        }
    }
    assert_eq!(values(&shift_image(&image, 0, 0).unwrap()), values(&image));
    assert!(shift_image(&image, 4, 0).is_err());
}

#[test]
fn the_schedule_warms_up_then_decays_by_a_cosine_and_bad_settings_are_refused() {
    let c = AdamWConfig {
        peak_lr: 1.0,
        final_lr: 0.1,
        warmup_steps: 10,
        decay_steps: 110,
        ..AdamWConfig::default()
    };
    assert!((c.learning_rate(0) - 0.1).abs() < 1e-12);
    assert!((c.learning_rate(9) - 1.0).abs() < 1e-12);
    assert!((c.learning_rate(10) - 1.0).abs() < 1e-12);
    // Half-way through the decay the cosine is at the mid-point of peak and final.
    assert!((c.learning_rate(60) - 0.55).abs() < 1e-12);
    assert!((c.learning_rate(110) - 0.1).abs() < 1e-12);
    assert!((c.learning_rate(10_000) - 0.1).abs() < 1e-12);
    let rates: Vec<f64> = (10..=110).map(|s| c.learning_rate(s)).collect();
    assert!(rates.windows(2).all(|w| w[1] <= w[0]));
    for bad in [
        AdamWConfig {
            peak_lr: f64::NAN,
            ..c.clone()
        },
        AdamWConfig {
            final_lr: 2.0,
            ..c.clone()
        },
        AdamWConfig {
            beta2: 1.0,
            ..c.clone()
        },
        AdamWConfig {
            decay_steps: 10,
            ..c.clone()
        },
    ] {
        assert!(AdamW::new(bad).is_err());
    }
}
