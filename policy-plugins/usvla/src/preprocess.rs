//! Image preprocessing: bilinear resize, resize-with-pad, centre crop, CLAHE on the Lab
//! lightness channel, and conversion to `[3, H, W]` tensors in [-1, 1].
//!
//! Images here are interleaved RGB `u8` buffers (`height * width * 3`).

use candle_core::{Device, Tensor};
use policy_api::Image;

use crate::NetError;

/// An RGB image owned by the preprocessing pipeline.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl Rgb {
    /// Converts an observation image: grey is replicated to three channels, RGBA drops alpha.
    pub fn from_image(image: &Image) -> Result<Self, NetError> {
        let n = image
            .height
            .checked_mul(image.width)
            .ok_or_else(|| NetError::Input("image dimensions overflow".into()))?;
        if image.height == 0 || image.width == 0 {
            return Err(NetError::Input("empty image".into()));
        }
        if image.data.len() != n.saturating_mul(image.channels) {
            return Err(NetError::Input(format!(
                "image {}x{}x{} has {} bytes",
                image.height,
                image.width,
                image.channels,
                image.data.len()
            )));
        }
        let data = match image.channels {
            3 => image.data.clone(),
            1 => image.data.iter().flat_map(|&v| [v, v, v]).collect(),
            4 => image
                .data
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect(),
            c => {
                return Err(NetError::Input(format!(
                    "images need 1, 3 or 4 channels, got {c}"
                )));
            }
        };
        Ok(Self {
            height: image.height,
            width: image.width,
            data,
        })
    }

    fn at(&self, y: usize, x: usize, c: usize) -> f32 {
        f32::from(self.data[(y * self.width + x) * 3 + c])
    }
}

/// Source coordinate and weights of bilinear sampling with half-pixel centres
/// (`align_corners = false`, no antialiasing): `(i0, i1, weight of i1)` per output sample.
fn taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// Bilinear resize to `height x width`, rounding to the nearest integer.
pub fn resize_bilinear(image: &Rgb, height: usize, width: usize) -> Rgb {
    let ty = taps(image.height, height);
    let tx = taps(image.width, width);
    let mut data = Vec::with_capacity(height * width * 3);
    for &(y0, y1, fy) in &ty {
        for &(x0, x1, fx) in &tx {
            for c in 0..3 {
                let top = image.at(y0, x0, c) * (1.0 - fx) + image.at(y0, x1, c) * fx;
                let bottom = image.at(y1, x0, c) * (1.0 - fx) + image.at(y1, x1, c) * fx;
                let v = top * (1.0 - fy) + bottom * fy;
                data.push(v.round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    Rgb {
        height,
        width,
        data,
    }
}

/// Aspect-preserving resize into a `side x side` square with centred zero padding.
pub fn resize_with_pad(image: &Rgb, side: usize) -> Rgb {
    let ratio = (image.width as f64 / side as f64).max(image.height as f64 / side as f64);
    let rh = ((image.height as f64 / ratio) as usize).clamp(1, side);
    let rw = ((image.width as f64 / ratio) as usize).clamp(1, side);
    let resized = resize_bilinear(image, rh, rw);
    let (top, left) = ((side - rh) / 2, (side - rw) / 2);
    let mut data = vec![0u8; side * side * 3];
    for y in 0..rh {
        let src = &resized.data[y * rw * 3..(y + 1) * rw * 3];
        let start = ((top + y) * side + left) * 3;
        data[start..start + rw * 3].copy_from_slice(src);
    }
    Rgb {
        height: side,
        width: side,
        data,
    }
}

/// Centre crop to `size x size` (`size` at most the smaller side).
pub fn center_crop(image: &Rgb, size: usize) -> Rgb {
    let size = size.min(image.height).min(image.width);
    let top = (image.height - size) / 2;
    let left = (image.width - size) / 2;
    let mut data = Vec::with_capacity(size * size * 3);
    for y in top..top + size {
        let start = (y * image.width + left) * 3;
        data.extend_from_slice(&image.data[start..start + size * 3]);
    }
    Rgb {
        height: size,
        width: size,
        data,
    }
}

fn reflect101(i: usize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let m = i % period;
    if m < n { m } else { period - m }
}

/// Contrast-limited adaptive histogram equalisation of a grey `u8` plane, as OpenCV's
/// `createCLAHE(clip, (tiles_x, tiles_y))`: integer clip limit `max(1, clip * tile_area / 256)`,
/// excess spread evenly with the remainder on every `256 / residual`-th bin, one LUT per
/// tile, bilinear blending between tile centres. Images not divisible by the tile grid are
/// extended with reflect-101 borders for the histograms.
pub fn clahe(
    gray: &[u8],
    height: usize,
    width: usize,
    clip: f64,
    tiles_x: usize,
    tiles_y: usize,
) -> Vec<u8> {
    const BINS: usize = 256;
    let ext_h = height.div_ceil(tiles_y) * tiles_y;
    let ext_w = width.div_ceil(tiles_x) * tiles_x;
    let (tile_h, tile_w) = (ext_h / tiles_y, ext_w / tiles_x);
    let area = tile_h * tile_w;
    let clip_limit = if clip > 0.0 {
        ((clip * area as f64 / BINS as f64) as usize).max(1)
    } else {
        0
    };
    let lut_scale = (BINS - 1) as f32 / area as f32;
    let mut luts = vec![[0u8; BINS]; tiles_x * tiles_y];
    for ty in 0..tiles_y {
        for tx in 0..tiles_x {
            let mut hist = [0usize; BINS];
            for y in ty * tile_h..(ty + 1) * tile_h {
                let sy = if y < height { y } else { reflect101(y, height) };
                for x in tx * tile_w..(tx + 1) * tile_w {
                    let sx = if x < width { x } else { reflect101(x, width) };
                    hist[usize::from(gray[sy * width + sx])] += 1;
                }
            }
            if clip_limit > 0 {
                let mut clipped = 0;
                for h in hist.iter_mut() {
                    if *h > clip_limit {
                        clipped += *h - clip_limit;
                        *h = clip_limit;
                    }
                }
                let batch = clipped / BINS;
                let mut residual = clipped - batch * BINS;
                for h in hist.iter_mut() {
                    *h += batch;
                }
                if let Some(step) = BINS.checked_div(residual) {
                    let step = step.max(1);
                    let mut i = 0;
                    while i < BINS && residual > 0 {
                        hist[i] += 1;
                        i += step;
                        residual -= 1;
                    }
                }
            }
            let lut = &mut luts[ty * tiles_x + tx];
            let mut sum = 0usize;
            for (i, h) in hist.iter().enumerate() {
                sum += h;
                lut[i] = (sum as f32 * lut_scale).round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
    }
    let inv_tw = 1.0f32 / tile_w as f32;
    let inv_th = 1.0f32 / tile_h as f32;
    let mut out = vec![0u8; height * width];
    for y in 0..height {
        let tyf = y as f32 * inv_th - 0.5;
        let ty1f = tyf.floor();
        let ya = tyf - ty1f;
        let ty1 = (ty1f.max(0.0)) as usize;
        let ty2 = ((ty1f as i64 + 1).max(0) as usize).min(tiles_y - 1);
        for x in 0..width {
            let txf = x as f32 * inv_tw - 0.5;
            let tx1f = txf.floor();
            let xa = txf - tx1f;
            let tx1 = (tx1f.max(0.0)) as usize;
            let tx2 = ((tx1f as i64 + 1).max(0) as usize).min(tiles_x - 1);
            let v = usize::from(gray[y * width + x]);
            let l = |ty: usize, tx: usize| f32::from(luts[ty * tiles_x + tx][v]);
            let res = (l(ty1, tx1) * (1.0 - xa) + l(ty1, tx2) * xa) * (1.0 - ya)
                + (l(ty2, tx1) * (1.0 - xa) + l(ty2, tx2) * xa) * ya;
            out[y * width + x] = res.round_ties_even().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

const WHITE_X: f32 = 0.950_456;
const WHITE_Z: f32 = 1.088_754;

fn srgb_to_linear(v: f32) -> f32 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

fn linear_to_srgb(v: f32) -> f32 {
    if v <= 0.003_130_8 {
        v * 12.92
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// sRGB (0..255) to CIE Lab (D65): L in 0..100.
pub fn rgb_to_lab(rgb: [u8; 3]) -> [f32; 3] {
    let [r, g, b] = rgb.map(|v| srgb_to_linear(f32::from(v) / 255.0));
    let x = (0.412_453 * r + 0.357_580 * g + 0.180_423 * b) / WHITE_X;
    let y = 0.212_671 * r + 0.715_160 * g + 0.072_169 * b;
    let z = (0.019_334 * r + 0.119_193 * g + 0.950_227 * b) / WHITE_Z;
    let f = |t: f32| {
        if t > 0.008_856 {
            t.cbrt()
        } else {
            7.787 * t + 16.0 / 116.0
        }
    };
    let l = if y > 0.008_856 {
        116.0 * y.cbrt() - 16.0
    } else {
        903.3 * y
    };
    [l, 500.0 * (f(x) - f(y)), 200.0 * (f(y) - f(z))]
}

/// CIE Lab (D65) back to sRGB (0..255, rounded and clamped).
pub fn lab_to_rgb(lab: [f32; 3]) -> [u8; 3] {
    let [l, a, b] = lab;
    let fy = (l + 16.0) / 116.0;
    let fx = fy + a / 500.0;
    let fz = fy - b / 200.0;
    let inv = |t: f32| {
        if t > 6.0 / 29.0 {
            t * t * t
        } else {
            (t - 16.0 / 116.0) / 7.787
        }
    };
    let y = if l > 903.3 * 0.008_856 {
        inv(fy)
    } else {
        l / 903.3
    };
    let x = inv(fx) * WHITE_X;
    let z = inv(fz) * WHITE_Z;
    let r = 3.240_479 * x - 1.537_15 * y - 0.498_535 * z;
    let g = -0.969_256 * x + 1.875_992 * y + 0.041_556 * z;
    let bl = 0.055_648 * x - 0.204_043 * y + 1.057_311 * z;
    [r, g, bl].map(|v| {
        (linear_to_srgb(v.clamp(0.0, 1.0)) * 255.0)
            .round()
            .clamp(0.0, 255.0) as u8
    })
}

/// CLAHE (clip 2.0, 8 x 8 tiles) on the Lab lightness (scaled to 0..255), colour kept.
pub fn clahe_lightness(image: &Rgb) -> Rgb {
    let labs: Vec<[f32; 3]> = image
        .data
        .chunks_exact(3)
        .map(|p| rgb_to_lab([p[0], p[1], p[2]]))
        .collect();
    let lightness: Vec<u8> = labs
        .iter()
        .map(|l| (l[0] * 255.0 / 100.0).round().clamp(0.0, 255.0) as u8)
        .collect();
    let equalised = clahe(&lightness, image.height, image.width, 2.0, 8, 8);
    let data = labs
        .iter()
        .zip(&equalised)
        .flat_map(|(lab, &l)| lab_to_rgb([f32::from(l) * 100.0 / 255.0, lab[1], lab[2]]))
        .collect();
    Rgb {
        height: image.height,
        width: image.width,
        data,
    }
}

/// The ultrasound pipeline: centre crop to `min(448, h, w)`, resize to `side`, CLAHE on
/// lightness.
pub fn ultrasound(image: &Rgb, side: usize) -> Rgb {
    let crop = center_crop(image, 448.min(image.height).min(image.width));
    clahe_lightness(&resize_bilinear(&crop, side, side))
}

/// `[3, H, W]` f32 tensor in [-1, 1] (`x / 255 * 2 - 1`).
pub fn to_tensor(image: &Rgb, device: &Device) -> Result<Tensor, NetError> {
    let plane = image.height * image.width;
    let mut chw = vec![0f32; 3 * plane];
    for (i, p) in image.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * plane + i] = f32::from(p[c]) / 255.0 * 2.0 - 1.0;
        }
    }
    Ok(Tensor::from_vec(
        chw,
        (3, image.height, image.width),
        device,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grey(h: usize, w: usize, f: impl Fn(usize, usize) -> u8) -> Rgb {
        let data = (0..h * w).flat_map(|i| [f(i / w, i % w); 3]).collect();
        Rgb {
            height: h,
            width: w,
            data,
        }
    }

    #[test]
    fn bilinear_upsampling_matches_hand_computation() {
        // 1 x 2 -> 1 x 4: sources at -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped tap).
        let img = grey(1, 2, |_, x| if x == 0 { 0 } else { 100 });
        let out = resize_bilinear(&img, 1, 4);
        let row: Vec<u8> = out.data.chunks(3).map(|p| p[0]).collect();
        assert_eq!(row, vec![0, 25, 75, 100]);
        // 2 x 2 -> 1 x 1: the mean of four pixels.
        let img = grey(2, 2, |y, x| [10, 20, 30, 40][y * 2 + x]);
        assert_eq!(resize_bilinear(&img, 1, 1).data, vec![25, 25, 25]);
    }

    #[test]
    fn resize_with_pad_centres_a_wide_image() {
        // 2 x 4 white image into 4 x 4: resized to 2 x 4, one zero row above and below.
        let img = grey(2, 4, |_, _| 255);
        let out = resize_with_pad(&img, 4);
        let rows: Vec<u8> = out.data.chunks(12).map(|r| r[0]).collect();
        assert_eq!(rows, vec![0, 255, 255, 0]);
    }

    #[test]
    fn centre_crop_takes_the_middle() {
        let img = grey(4, 6, |y, x| (y * 6 + x) as u8);
        let out = center_crop(&img, 2);
        let v: Vec<u8> = out.data.chunks(3).map(|p| p[0]).collect();
        assert_eq!(v, vec![8, 9, 14, 15]);
        // 480 x 640 -> 448 x 448 crop from row 16, column 96.
        let img = grey(480, 640, |y, x| ((y + x) % 256) as u8);
        let out = center_crop(&img, 448);
        assert_eq!((out.height, out.width), (448, 448));
        assert_eq!(out.data[0], 16 + 96);
    }

    #[test]
    fn clahe_of_a_constant_image_matches_hand_computation() {
        // 224 x 224, tiles of 28 x 28 = 784 pixels; clip limit int(2 * 784 / 256) = 6.
        // Bin 100 keeps 6 of 784; 778 excess: 3 to every bin, residual 10 on bins 0, 25, .., 225.
        // CDF at 100: 101 * 3 + 6 + 5 = 314; LUT = round(314 * 255 / 784) = 102.
        let img = vec![100u8; 224 * 224];
        let out = clahe(&img, 224, 224, 2.0, 8, 8);
        assert!(out.iter().all(|&v| v == 102), "{:?}", &out[..8]);
    }

    #[test]
    fn clahe_of_two_halves_stretches_contrast() {
        // Left half 100, right half 110: far from the boundary each tile is constant (102 for
        // bin 100; for bin 110: 111 * 3 + 6 + 5 = 344 -> round(344 * 255 / 784) = 112).
        let img: Vec<u8> = (0..224 * 224)
            .map(|i| if i % 224 < 112 { 100 } else { 110 })
            .collect();
        let out = clahe(&img, 224, 224, 2.0, 8, 8);
        assert_eq!(out[100 * 224 + 5], 102);
        assert_eq!(out[100 * 224 + 220], 112);
    }

    #[test]
    fn clahe_matches_opencv_bit_for_bit() {
        // Outputs of cv2.createCLAHE(2.0, (8, 8)).apply (reference/make_clahe_golden.py).
        for (h, w) in [(224usize, 224usize), (100, 130)] {
            let input: Vec<u8> = (0..h * w)
                .map(|i| {
                    let (y, x) = ((i / w) as u64, (i % w) as u64);
                    (((x * x + 3 * y * y + x * y) / 37 + (x ^ y) % 23) % 256) as u8
                })
                .collect();
            let path = format!(
                "{}/tests/golden/clahe_{h}x{w}.u8",
                env!("CARGO_MANIFEST_DIR")
            );
            let expected = std::fs::read(path).unwrap();
            let out = clahe(&input, h, w, 2.0, 8, 8);
            let differing = out.iter().zip(&expected).filter(|(a, b)| a != b).count();
            assert_eq!(
                differing, 0,
                "{h}x{w}: {differing} pixels differ from OpenCV"
            );
        }
    }

    #[test]
    fn grey_survives_the_lab_round_trip() {
        for v in [0u8, 1, 17, 64, 128, 200, 255] {
            let back = lab_to_rgb(rgb_to_lab([v, v, v]));
            for c in back {
                assert!((i32::from(c) - i32::from(v)).abs() <= 1, "{v} -> {back:?}");
            }
        }
        let lab = rgb_to_lab([255, 255, 255]);
        assert!((lab[0] - 100.0).abs() < 1e-3 && lab[1].abs() < 1e-2 && lab[2].abs() < 1e-2);
    }

    #[test]
    fn ultrasound_pipeline_gives_224_square() {
        let img = grey(480, 640, |y, x| ((y * 3 + x) % 256) as u8);
        let out = ultrasound(&img, 224);
        assert_eq!(
            (out.height, out.width, out.data.len()),
            (224, 224, 224 * 224 * 3)
        );
        let t = to_tensor(&out, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[3, 224, 224]);
    }

    #[test]
    fn odd_channel_counts_are_refused() {
        let image = Image::new(2, 2, 2, vec![0; 8]).unwrap();
        assert!(Rgb::from_image(&image).is_err());
        let image = Image::new(2, 2, 1, vec![7; 4]).unwrap();
        assert_eq!(Rgb::from_image(&image).unwrap().data, vec![7; 12]);
    }
}
