//! Adam with a global gradient-norm clip, over host-side state.
//!
//! burn computes the gradients; this module reads them per parameter (in the module's
//! visiting order, which is fixed), scales them by `min(1, max_norm / ‖g‖)` over *all*
//! parameters together (burn's clipping is per parameter), and applies Adam. The moment
//! vectors are plain `Vec<f32>`s so a checkpoint holds them exactly.
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Adam state and constants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    /// β1. Default 0.9.
    pub beta1: f32,
    /// β2. Default 0.999.
    pub beta2: f32,
    /// ε. Default 1e-8.
    pub eps: f32,
    /// Steps taken (for bias correction).
    pub step: u64,
    /// First moments, one vector per parameter in visiting order.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
}

impl Default for Adam {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0, m: Vec::new(), v: Vec::new() }
    }
}

/// Host copies of every float parameter, in visiting order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostParams {
    /// Shapes.
    pub shapes: Vec<Vec<usize>>,
    /// Values, row-major.
    pub values: Vec<Vec<f32>>,
}

/// A tensor's values on the host, row-major (the one device -> host copy the learner uses).
pub fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().as_slice::<f32>().expect("f32 data").to_vec()
}

struct ReadParams(HostParams);
impl ModuleVisitor for ReadParams {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let t = p.val();
        self.0.shapes.push(t.dims().to_vec());
        self.0.values.push(host(t));
    }
}

/// Every parameter of `m` on the host.
pub fn read_params<M: Module>(m: &M) -> HostParams {
    let mut r = ReadParams(HostParams { shapes: Vec::new(), values: Vec::new() });
    m.visit(&mut r);
    r.0
}

struct ReadGrads<'a> {
    grads: &'a GradientsParams,
    out: Vec<Option<Vec<f32>>>,
}
impl ModuleVisitor for ReadGrads<'_> {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        self.out.push(self.grads.get::<D>(p.id).map(host));
    }
}

/// The gradients of `m`'s parameters (None where a parameter got none), in visiting order.
pub fn read_grads<M: Module>(m: &M, grads: &GradientsParams) -> Vec<Option<Vec<f32>>> {
    let mut r = ReadGrads { grads, out: Vec::new() };
    m.visit(&mut r);
    r.out
}

/// Global L2 norm over all gradients.
pub fn global_norm(grads: &[Option<Vec<f32>>]) -> f32 {
    // Each parameter's sum of squares in f32 over 8 lanes (vectorised), the totals in f64.
    let sq = |g: &[f32]| {
        let mut acc = [0.0f32; 8];
        let chunks = g.chunks_exact(8);
        let tail: f32 = chunks.remainder().iter().map(|x| x * x).sum();
        for c in chunks {
            for (a, x) in acc.iter_mut().zip(c) {
                *a += x * x;
            }
        }
        acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64
    };
    grads.iter().flatten().map(|g| sq(g)).sum::<f64>().sqrt() as f32
}

struct Replace<F: FnMut(usize, &mut Vec<f32>)> {
    idx: usize,
    f: F,
}
impl<F: FnMut(usize, &mut Vec<f32>)> ModuleMapper for Replace<F> {
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, t, mapper) = p.consume();
        let device = t.device();
        let dims = t.dims();
        let mut values = host(t);
        (self.f)(self.idx, &mut values);
        self.idx += 1;
        let t = Tensor::<D>::from_data(TensorData::new(values, dims), &device).require_grad();
        Param::from_mapped_value(id, t, mapper)
    }
}

/// Overwrites every parameter of `m` from host values (checkpoint loading).
pub fn write_params<M: Module>(m: M, p: &HostParams) -> M {
    m.map(&mut Replace {
        idx: 0,
        f: |i: usize, v: &mut Vec<f32>| {
            assert_eq!(
                v.len(),
                p.values[i].len(),
                "parameter {i}: checkpoint shape differs from the model"
            );
            v.copy_from_slice(&p.values[i]);
        },
    })
}

/// The constants of one Adam step.
#[derive(Debug, Clone, Copy)]
struct AdamStep {
    scale: f32,
    b1: f32,
    b2: f32,
    bc1: f32,
    bc2: f32,
    lr: f32,
    eps: f32,
}

/// One parameter's Adam update, element by element over equal-length slices (zipped, so the
/// compiler vectorises it: no index bounds checks in the loop).
fn adam_update(w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamStep) {
    assert!(
        g.len() == w.len() && m.len() == w.len() && v.len() == w.len(),
        "Adam: gradient or moment length differs from the parameter's"
    );
    let (inv_bc1, inv_bc2) = (1.0 / c.bc1, 1.0 / c.bc2);
    for (((w, &g), m), v) in w.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let g = g * c.scale;
        *m = c.b1 * *m + (1.0 - c.b1) * g;
        *v = c.b2 * *v + (1.0 - c.b2) * g * g;
        *w -= c.lr * (*m * inv_bc1) / ((*v * inv_bc2).sqrt() + c.eps);
    }
}

impl Adam {
    /// Clips `grads` to `max_norm` globally and takes one Adam step at `lr`.
    /// Returns the pre-clip global norm.
    pub fn step<M: Module>(
        &mut self,
        m: M,
        grads: GradientsParams,
        lr: f64,
        max_norm: f32,
    ) -> (M, f32) {
        let g = read_grads(&m, &grads);
        let norm = global_norm(&g);
        let scale = if norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 };
        if self.m.len() != g.len() {
            self.m = g.iter().map(|_| Vec::new()).collect();
            self.v = self.m.clone();
        }
        self.step += 1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        let lr = lr as f32;
        let (ms, vs) = (&mut self.m, &mut self.v);
        let m = m.map(&mut Replace {
            idx: 0,
            f: |i: usize, w: &mut Vec<f32>| {
                let Some(gi) = &g[i] else { return };
                if ms[i].len() != w.len() {
                    ms[i] = vec![0.0; w.len()];
                    vs[i] = vec![0.0; w.len()];
                }
                adam_update(
                    w,
                    gi,
                    &mut ms[i],
                    &mut vs[i],
                    AdamStep { scale, b1, b2, bc1, bc2, lr, eps },
                );
            },
        });
        (m, norm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_update_matches_the_closed_form() {
        let c = |step: i32| AdamStep {
            scale: 0.5,
            b1: 0.9,
            b2: 0.999,
            bc1: 1.0 - 0.9f32.powi(step),
            bc2: 1.0 - 0.999f32.powi(step),
            lr: 0.01,
            eps: 1e-8,
        };
        let g = [2.0f32, -4.0, 0.0, 1e-3, -7.0];
        let (mut w, mut m, mut v) = ([1.0f32; 5], [0.0f32; 5], [0.0f32; 5]);
        // Step 1: m̂ = g', v̂ = g'^2, so each weight moves by lr against the gradient's sign.
        adam_update(&mut w, &g, &mut m, &mut v, c(1));
        for k in 0..5 {
            let want = if g[k] == 0.0 { 1.0 } else { 1.0 - 0.01 * g[k].signum() };
            assert!((w[k] - want).abs() < 1e-5, "w[{k}] = {} want {want}", w[k]);
        }
        // Step 2 by hand, in f64.
        let w1 = w;
        adam_update(&mut w, &g, &mut m, &mut v, c(2));
        for k in 0..5 {
            let gs = g[k] as f64 * 0.5;
            let m2 = 0.9 * (0.1 * gs) + 0.1 * gs;
            let v2 = 0.999 * (0.001 * gs * gs) + 0.001 * gs * gs;
            let want = w1[k] as f64
                - 0.01 * (m2 / (1.0 - 0.81)) / ((v2 / (1.0 - 0.999f64.powi(2))).sqrt() + 1e-8);
            assert!((w[k] as f64 - want).abs() < 1e-5, "w[{k}] = {} want {want}", w[k]);
        }
    }

    #[test]
    fn global_norm_covers_every_element() {
        let a: Vec<f32> = (0..13).map(|i| i as f32 * 0.25 - 1.0).collect();
        let b: Vec<f32> = vec![3.0; 3];
        let want = a.iter().chain(&b).map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
        let got = global_norm(&[Some(a), None, Some(b)]);
        assert!((got as f64 - want).abs() < 1e-5 * want, "{got} vs {want}");
    }
}
