//! Element-wise kernels on `f32` slices that the compiler vectorises (AVX2 with the
//! workspace's x86-64-v3 build): the exponential and the activations built on it, with their
//! derivatives written in terms of the saved output, so a backward pass never recomputes an
//! exponential.
//!
//! burn flex maps `f32::exp` (a libm call, one element at a time) over a buffer, a large
//! share of a PS-Net training step in the profile. [`exp`] here is the Cephes single-precision polynomial
//! (range reduction by ln 2, degree-6 polynomial), within 2 ulp of libm on the range it is
//! used (see the tests), and branch-free so a loop over it vectorises.

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in two so that `n * LN2_HI` is exact for |n| < 2^9.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// e^x for x in [-87, 88] (inputs outside are clamped: e^-87 ~ 1.6e-38, e^88 ~ 1.7e38); NaN in
/// gives NaN out.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // max/min return the non-NaN operand, so xc is finite (NaN is restored at the end);
    // `clamp` would carry the NaN into the bit tricks below.
    #[allow(clippy::manual_clamp)]
    let xc = x.max(-87.0).min(88.0);
    // n = round(xc / ln 2) by the 1.5 * 2^23 trick: the sum's low mantissa bits hold n, so
    // no float-to-int conversion (which would not vectorise with Rust's saturating `as`).
    const MAGIC: f32 = 12_582_912.0;
    let t = xc.mul_add(LOG2E, MAGIC);
    let n = t - MAGIC;
    let ni = t.to_bits() as i32 - MAGIC.to_bits() as i32;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    // Cephes' coefficient as published (in f32 it is 0.5).
    #[allow(clippy::excessive_precision)]
    let c5 = 5.000_000_1e-1;
    p = p.mul_add(r, c5);
    let y = p.mul_add(r * r, r) + 1.0;
    // 2^n from the exponent bits (n + 127 is in [1, 254] after the clamp).
    let scale = f32::from_bits(((ni + 127) as u32) << 23);
    let out = y * scale;
    if x.is_nan() { x } else { out }
}

/// ELU (alpha 1) in place: x if x > 0 else e^x - 1.
pub fn elu_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        let e = exp(v.min(0.0)) - 1.0;
        *v = if *v > 0.0 { *v } else { e };
    }
}

/// ELU's backward from its output `y` and the incoming gradient `g`, in place on `g`:
/// dy/dx = 1 where y > 0, else y + 1 (= e^x).
pub fn elu_backward_inplace(y: &[f32], g: &mut [f32]) {
    assert_eq!(y.len(), g.len(), "elu backward: output and gradient lengths differ");
    for (g, &y) in g.iter_mut().zip(y) {
        *g *= if y > 0.0 { 1.0 } else { y + 1.0 };
    }
}

/// Logistic sigmoid in place: 1 / (1 + e^-x), from e^-|x| so that no exponential overflows.
pub fn sigmoid_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        let e = exp(-v.abs());
        let s = 1.0 / (1.0 + e);
        *v = if *v >= 0.0 { s } else { e * s };
    }
}

/// tanh in place, as 2 sigmoid(2x) - 1 written from e^-2|x|.
pub fn tanh_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        let e = exp(-2.0 * v.abs());
        let t = (1.0 - e) / (1.0 + e);
        *v = if *v >= 0.0 { t } else { -t };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        let mut worst = (0u32, 0.0f32);
        let mut x = -87.0f32;
        while x < 88.0 {
            let u = ulps(exp(x), x.exp());
            if u > worst.0 {
                worst = (u, x);
            }
            x += 0.000_731;
        }
        assert!(worst.0 <= 2, "exp({}) is {} ulp from libm", worst.1, worst.0);
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(-1e4) >= 0.0 && exp(-1e4) < 1e-37);
        assert!(exp(1e4).is_finite());
    }

    #[test]
    fn activations_match_their_definitions() {
        let xs: Vec<f32> =
            (-2000..=2000).map(|i| i as f32 * 0.01).chain([-100.0, 100.0, 0.0, -0.0]).collect();
        let mut e = xs.clone();
        elu_inplace(&mut e);
        let mut s = xs.clone();
        sigmoid_inplace(&mut s);
        let mut t = xs.clone();
        tanh_inplace(&mut t);
        for (i, &x) in xs.iter().enumerate() {
            let want_e = if x > 0.0 { x } else { x.exp_m1() };
            assert!((e[i] - want_e).abs() <= 1e-6 * want_e.abs().max(1.0), "elu({x}) = {}", e[i]);
            let want_s = 1.0 / (1.0 + (-x as f64).exp());
            assert!((s[i] as f64 - want_s).abs() <= 1e-6, "sigmoid({x}) = {}", s[i]);
            assert!((t[i] - x.tanh()).abs() <= 1e-6, "tanh({x}) = {}", t[i]);
        }
        // Gradient of ELU from its output: 1 above zero, e^x below.
        let mut g = vec![2.0; xs.len()];
        elu_backward_inplace(&e, &mut g);
        for (i, &x) in xs.iter().enumerate() {
            let want = 2.0 * if x > 0.0 { 1.0 } else { x.exp() };
            assert!((g[i] - want).abs() <= 2e-6, "elu'({x}) = {}", g[i] / 2.0);
        }
    }
}
