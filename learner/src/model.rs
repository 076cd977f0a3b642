//! Networks and the observation normaliser.
//!
//! [`ActorCritic`] is an MLP actor and an MLP critic (ELU, legged_gym sizes) with a learned
//! per-joint log-std. Its surface — `act(obs) -> means`, `value(privileged) -> V`,
//! `log_std()` — is what PPO and the exporter use; the PS-Net replaces it behind the same
//! calls. Inputs arrive already normalised by [`Normalizer`] (host-side statistics, saved in
//! the checkpoint, folded into the ONNX graph as a Sub/Div).
use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// A plain MLP: ELU between layers, none after the last.
#[derive(Module, Debug)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// An MLP `input -> hidden... -> output`.
    pub fn new(input: usize, hidden: &[usize], output: usize, device: &Device) -> Self {
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        dims.push(output);
        Self {
            layers: dims.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect(),
        }
    }

    /// `[B, input] -> [B, output]`.
    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = crate::fused::linear(l, x);
            if i < last {
                x = elu(x);
            }
        }
        x
    }
}

/// ELU (alpha 1): one vectorised pass forward and one backward from the saved output on
/// flex ([`crate::fused`]); elsewhere `r + (exp(x - r) - 1)` with `r = relu(x)`, which never
/// feeds a positive argument to exp (burn 0.22's `activation::elu` masks `exp(x)`, whose
/// backward is then inf x 0 for a large activation).
pub fn elu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    crate::fused::elu(x)
}

/// The MLP actor-critic.
#[derive(Module, Debug)]
pub struct ActorCritic {
    /// Policy network: normalised policy obs -> 12 action means.
    pub actor: Mlp,
    /// Value network: normalised privileged obs -> V.
    pub critic: Mlp,
    /// Per-joint log standard deviation.
    pub log_std: Param<Tensor<1>>,
}

impl ActorCritic {
    /// A fresh network.
    pub fn new(
        obs_dim: usize,
        privileged_dim: usize,
        actions: usize,
        cfg: &crate::config::LearnerConfig,
        device: &Device,
    ) -> Self {
        let log_std = Tensor::<1>::from_data(
            TensorData::new(vec![cfg.init_std.ln(); actions], [actions]),
            device,
        )
        .require_grad();
        Self {
            actor: Mlp::new(obs_dim, &cfg.actor_hidden, actions, device),
            critic: Mlp::new(privileged_dim, &cfg.critic_hidden, 1, device),
            log_std: Param::from_tensor(log_std),
        }
    }

    /// `[B, obs_dim] -> [B, 12]` action means.
    pub fn act(&self, obs: Tensor<2>) -> Tensor<2> {
        self.actor.forward(obs)
    }

    /// `[B, privileged_dim] -> [B]` values.
    pub fn value(&self, privileged: Tensor<2>) -> Tensor<1> {
        let v = self.critic.forward(privileged);
        let b = v.dims()[0];
        v.reshape([b])
    }

    /// `[12]` log-std.
    pub fn log_std(&self) -> Tensor<1> {
        self.log_std.val()
    }
}

/// Running mean and variance of an observation vector (parallel Welford merge).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension variance.
    pub var: Vec<f64>,
    /// Samples seen.
    pub count: f64,
}

/// Added to the variance before the square root.
pub const NORMALIZER_EPS: f64 = 1e-2;

impl Normalizer {
    /// Identity statistics for `dim` values.
    pub fn new(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 0.0 }
    }

    /// Merges the statistics of `rows` (`[n, dim]` flattened).
    pub fn update(&mut self, rows: &[f32]) {
        let dim = self.mean.len();
        let n = rows.len() / dim;
        if n == 0 {
            return;
        }
        let mut m = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for (a, &x) in m.iter_mut().zip(r) {
                *a += x as f64;
            }
        }
        m.iter_mut().for_each(|a| *a /= n as f64);
        let mut v = vec![0.0f64; dim];
        for r in rows.chunks_exact(dim) {
            for ((a, &x), mu) in v.iter_mut().zip(r).zip(&m) {
                *a += (x as f64 - mu).powi(2);
            }
        }
        v.iter_mut().for_each(|a| *a /= n as f64);
        let (na, nb) = (self.count, n as f64);
        let tot = na + nb;
        for i in 0..dim {
            let delta = m[i] - self.mean[i];
            let m2 = self.var[i] * na + v[i] * nb + delta * delta * na * nb / tot;
            self.mean[i] += delta * nb / tot;
            self.var[i] = m2 / tot;
        }
        self.count = tot;
    }

    /// Per-dimension standard deviation used for scaling.
    pub fn std(&self) -> Vec<f32> {
        self.var.iter().map(|v| (v + NORMALIZER_EPS).sqrt() as f32).collect()
    }

    /// Normalises `rows` in place.
    pub fn apply(&self, rows: &mut [f32]) {
        let dim = self.mean.len();
        let std = self.std();
        for r in rows.chunks_exact_mut(dim) {
            for i in 0..dim {
                r[i] = (r[i] - self.mean[i] as f32) / std[i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elu_matches_burn_and_stays_finite() {
        let d = crate::ppo::default_device();
        let xs = vec![-30.0f32, -3.0, -0.5, -1e-6, 0.0, 1e-6, 0.7, 5.0];
        let x = Tensor::<1>::from_data(TensorData::new(xs.clone(), [xs.len()]), &d).require_grad();
        let y = elu(x.clone());
        let grad = y.clone().sum().backward();
        let (y, g) = (crate::optim::host(y), crate::optim::host(x.grad(&grad).unwrap()));
        for (i, &v) in xs.iter().enumerate() {
            let (want, dwant) = if v > 0.0 { (v, 1.0) } else { (v.exp() - 1.0, v.exp()) };
            assert!((y[i] - want).abs() <= 1e-6 * want.abs().max(1.0), "elu({v}) = {}", y[i]);
            assert!((g[i] - dwant).abs() < 1e-6, "elu'({v}) = {}", g[i]);
        }
        // A large activation: burn 0.22's `activation::elu` gives a NaN gradient here (inf x 0).
        let big = Tensor::<1>::from_data(TensorData::new(vec![200.0f32], [1]), &d).require_grad();
        let gb = elu(big.clone()).sum().backward();
        assert_eq!(crate::optim::host(big.grad(&gb).unwrap()), vec![1.0]);
    }

    #[test]
    fn normalizer_merges_like_one_pass() {
        let data: Vec<f32> = (0..200).map(|i| ((i * 37) % 23) as f32 * 0.5 - 3.0).collect();
        let mut a = Normalizer::new(2);
        a.update(&data[..120]);
        a.update(&data[120..]);
        let mut b = Normalizer::new(2);
        b.update(&data);
        for i in 0..2 {
            assert!((a.mean[i] - b.mean[i]).abs() < 1e-9);
            assert!((a.var[i] - b.var[i]).abs() < 1e-9);
        }
    }
}
