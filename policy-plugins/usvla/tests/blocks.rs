//! Each building block against a naive loop implementation written here.

#![allow(clippy::needless_range_loop)] // the naive references are index loops on purpose

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use usvla_net::checkpoint::RandomInit;
use usvla_net::model::{
    bilinear_weights, positions_from_valid, relative_position_index, sincos_time_embedding,
};
use usvla_net::nn::{Init, LayerNorm, MASKED, RmsNorm, Source, attention, gelu_tanh, rms, rope};

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn attention_matches_explicit_loops_with_mask_bias_and_shared_kv() {
    let (heads, kv_heads, sq, sk, d) = (4, 2, 5, 7, 3);
    let q = random(heads * sq * d, 1);
    let k = random(kv_heads * sk * d, 2);
    let v = random(kv_heads * sk * d, 3);
    let bias = random(heads * sq * sk, 4);
    let mask: Vec<u8> = (0..sq * sk)
        .map(|i| u8::from((i * 7) % 5 != 0 || i % sk == 0))
        .collect();
    let dev = Device::Cpu;
    let out = attention(
        &Tensor::from_vec(q.clone(), (heads, sq, d), &dev).unwrap(),
        &Tensor::from_vec(k.clone(), (kv_heads, sk, d), &dev).unwrap(),
        &Tensor::from_vec(v.clone(), (kv_heads, sk, d), &dev).unwrap(),
        Some(&Tensor::from_vec(mask.clone(), (sq, sk), &dev).unwrap()),
        Some(&Tensor::from_vec(bias.clone(), (heads, sq, sk), &dev).unwrap()),
    )
    .unwrap();
    let mut naive = vec![0f32; heads * sq * d];
    for h in 0..heads {
        let kh = h / (heads / kv_heads);
        for i in 0..sq {
            let mut logits = vec![0f32; sk];
            for j in 0..sk {
                let mut s = 0f32;
                for e in 0..d {
                    s += q[(h * sq + i) * d + e] * k[(kh * sk + j) * d + e];
                }
                logits[j] = s / (d as f32).sqrt()
                    + bias[(h * sq + i) * sk + j]
                    + if mask[i * sk + j] == 1 { 0.0 } else { MASKED };
            }
            let m = logits.iter().copied().fold(f32::MIN, f32::max);
            let exps: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
            let z: f32 = exps.iter().sum();
            for e in 0..d {
                let mut acc = 0f32;
                for j in 0..sk {
                    acc += exps[j] / z * v[(kh * sk + j) * d + e];
                }
                naive[(h * sq + i) * d + e] = acc;
            }
        }
    }
    assert!(max_abs_diff(&flat(&out), &naive) < 1e-5);
}

#[test]
fn gemma_rmsnorm_matches_the_formula() {
    let dim = 8;
    let x = random(3 * dim, 5);
    let mut init = RandomInit::new(9, &Device::Cpu, DType::F32);
    let norm = RmsNorm::new(&mut init, "n", dim).unwrap();
    let w = flat(&init.tensors["n.weight"]);
    let out = norm
        .forward(&Tensor::from_vec(x.clone(), (3, dim), &Device::Cpu).unwrap())
        .unwrap();
    let mut naive = vec![0f32; 3 * dim];
    for r in 0..3 {
        let row = &x[r * dim..(r + 1) * dim];
        let ms: f32 = row.iter().map(|v| v * v).sum::<f32>() / dim as f32;
        for c in 0..dim {
            naive[r * dim + c] = row[c] / (ms + 1e-6).sqrt() * (1.0 + w[c]);
        }
    }
    assert!(max_abs_diff(&flat(&out), &naive) < 1e-5);
    let plain = rms(
        &Tensor::from_vec(vec![3f32, 4.0], (1, 2), &Device::Cpu).unwrap(),
        0.0,
    )
    .unwrap();
    let expect = [3.0 / 12.5f32.sqrt(), 4.0 / 12.5f32.sqrt()];
    assert!(max_abs_diff(&flat(&plain), &expect) < 1e-6);
}

#[test]
fn layernorm_matches_the_formula() {
    let dim = 6;
    let x = random(2 * dim, 6);
    let mut init = RandomInit::new(3, &Device::Cpu, DType::F32);
    let norm = LayerNorm::new(&mut init, "ln", dim, 1e-6).unwrap();
    let (w, b) = (
        flat(&init.tensors["ln.weight"]),
        flat(&init.tensors["ln.bias"]),
    );
    let out = norm
        .forward(&Tensor::from_vec(x.clone(), (2, dim), &Device::Cpu).unwrap())
        .unwrap();
    let mut naive = vec![0f32; 2 * dim];
    for r in 0..2 {
        let row = &x[r * dim..(r + 1) * dim];
        let mean = row.iter().sum::<f32>() / dim as f32;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / dim as f32;
        for c in 0..dim {
            naive[r * dim + c] = (row[c] - mean) / (var + 1e-6).sqrt() * w[c] + b[c];
        }
    }
    assert!(max_abs_diff(&flat(&out), &naive) < 1e-5);
}

#[test]
fn rope_matches_split_half_rotation() {
    let (heads, seq, d) = (2, 4, 8);
    let x = random(heads * seq * d, 7);
    let positions = [0i64, 1, 5, 5];
    let out = rope(
        &Tensor::from_vec(x.clone(), (heads, seq, d), &Device::Cpu).unwrap(),
        &positions,
    )
    .unwrap();
    let mut naive = vec![0f32; x.len()];
    let half = d / 2;
    for h in 0..heads {
        for s in 0..seq {
            let base = (h * seq + s) * d;
            for i in 0..half {
                let theta = positions[s] as f64 / 10000f64.powf(2.0 * i as f64 / d as f64);
                let (c, sn) = (theta.cos() as f32, theta.sin() as f32);
                let (a, b) = (x[base + i], x[base + i + half]);
                naive[base + i] = a * c - b * sn;
                naive[base + i + half] = b * c + a * sn;
            }
        }
    }
    assert!(max_abs_diff(&flat(&out), &naive) < 1e-5);
}

#[test]
fn gelu_is_the_tanh_form() {
    let x = random(64, 8);
    let out = gelu_tanh(&Tensor::from_vec(x.clone(), 64, &Device::Cpu).unwrap()).unwrap();
    let naive: Vec<f32> = x
        .iter()
        .map(|&v| {
            let v = f64::from(v);
            (0.5 * v
                * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh()))
                as f32
        })
        .collect();
    assert!(max_abs_diff(&flat(&out), &naive) < 1e-5);
}

#[test]
fn relative_position_index_matches_beit_definition() {
    let grid = 3;
    let n = grid * grid;
    let index = relative_position_index(grid);
    let num_rel = (2 * grid - 1) * (2 * grid - 1) + 3;
    for i in 0..n {
        for j in 0..n {
            let (yi, xi) = ((i / grid) as i64, (i % grid) as i64);
            let (yj, xj) = ((j / grid) as i64, (j % grid) as i64);
            let expect =
                (yi - yj + grid as i64 - 1) * (2 * grid as i64 - 1) + (xi - xj + grid as i64 - 1);
            assert_eq!(i64::from(index[(i + 1) * (n + 1) + j + 1]), expect);
        }
    }
    assert_eq!(index[0] as usize, num_rel - 1);
    for k in 1..=n {
        assert_eq!(index[k] as usize, num_rel - 3, "class token as query");
        assert_eq!(
            index[k * (n + 1)] as usize,
            num_rel - 2,
            "class token as key"
        );
    }
    // Identical offsets share a table row; the zero offset is the table centre.
    assert_eq!(index[(n + 1) + 1], index[5 * (n + 1) + 5]);
    assert_eq!(
        index[(n + 1) + 1] as usize,
        (grid - 1) * (2 * grid - 1) + grid - 1
    );
}

#[test]
fn bilinear_token_resize_weights_are_pytorch_align_corners_false() {
    // 2 -> 4: sources -0.25 (clamped), 0.25, 0.75, 1.25 (clamped tap).
    let w = bilinear_weights(2, 4);
    assert_eq!(w, vec![1.0, 0.0, 0.75, 0.25, 0.25, 0.75, 0.0, 1.0]);
    // 14 -> 16: each row sums to one.
    let w = bilinear_weights(14, 16);
    for r in 0..16 {
        let s: f32 = w[r * 14..(r + 1) * 14].iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
    }
}

#[test]
fn positions_and_time_embedding() {
    assert_eq!(
        positions_from_valid(&[true, false, true, true, false], 0),
        vec![0, 0, 1, 2, 2]
    );
    assert_eq!(positions_from_valid(&[true, true], 3), vec![3, 4]);
    let e = flat(&sincos_time_embedding(0.5, 8, &Device::Cpu).unwrap());
    for i in 0..4 {
        let f = i as f64 / 3.0;
        let period = 4e-3 * (4.0f64 / 4e-3).powf(f);
        let arg = 0.5 * 2.0 * std::f64::consts::PI / period;
        assert!((e[i] - arg.sin() as f32).abs() < 1e-6);
        assert!((e[i + 4] - arg.cos() as f32).abs() < 1e-6);
    }
}

#[test]
fn random_init_refuses_duplicate_names() {
    let mut init = RandomInit::new(0, &Device::Cpu, DType::F32);
    init.tensor("a", &[2], Init::Zeros).unwrap();
    assert!(init.tensor("a", &[2], Init::Zeros).is_err());
}
