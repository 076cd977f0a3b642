//! PS-Net's auxiliary losses (MOVE, the reconstruction, KL and contrastive terms): their
//! targets, the terms of one batch and their weighted sum, and the collapse metric of the
//! contrastive latent.
use crate::config::LossWeights;
use burn::tensor::Tensor;

/// Targets of the reconstruction losses.
#[derive(Debug, Clone)]
pub struct AuxTargets {
    /// `[N, 45]` the successor frame o_{t+1} (pre-reset).
    pub next_frame: Tensor<2>,
    /// `[N]` 1 where the successor is of the same episode.
    pub next_mask: Tensor<1>,
    /// `[N, 3]` true base velocity.
    pub velocity: Tensor<2>,
    /// `[N, S * S]` the front cube face.
    pub front: Tensor<2>,
}

/// The auxiliary loss terms (each a `[1]` tensor).
#[derive(Debug, Clone)]
pub struct AuxLosses {
    /// VAE KL.
    pub kl: Tensor<1>,
    /// MSE(o_hat_{t+1}, o_{t+1}).
    pub obs: Tensor<1>,
    /// MSE(v_hat, v).
    pub vel: Tensor<1>,
    /// MSE(front face).
    pub front: Tensor<1>,
    /// SimSiam negative cosine, both directions.
    pub contrast: Tensor<1>,
}

impl AuxLosses {
    /// L_rec + L_contrast with the weights.
    pub fn total(&self, w: &LossWeights) -> Tensor<1> {
        self.kl.clone() * w.kl
            + self.obs.clone() * w.obs
            + self.vel.clone() * w.vel
            + self.front.clone() * w.front
            + self.contrast.clone() * w.contrast
    }
}

/// Mean over elements of KL(N(mu, exp(logvar)) || N(0, 1)).
pub fn kl_standard_normal(mu: Tensor<2>, logvar: Tensor<2>) -> Tensor<1> {
    ((logvar.clone() + 1.0 - mu.powi_scalar(2) - logvar.exp()) * -0.5).mean()
}

/// Mean over rows of -cos(a, b).
pub fn neg_cosine(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    let eps = 1e-8;
    let dot = (a.clone() * b.clone()).sum_dim(1);
    let na = a.powi_scalar(2).sum_dim(1).sqrt().clamp_min(eps);
    let nb = b.powi_scalar(2).sum_dim(1).sqrt().clamp_min(eps);
    (dot / (na * nb)).mean().neg()
}

/// The collapse metric: mean per-channel std of the l2-normalised rows of `z` (healthy is
/// near 1/sqrt(dim)).
pub fn collapse_metric(z: &[f32], dim: usize) -> f32 {
    let n = z.len() / dim;
    if n < 2 {
        return 0.0;
    }
    let rows: Vec<Vec<f32>> = z
        .chunks(dim)
        .map(|r| {
            let norm = r.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-8);
            r.iter().map(|x| x / norm).collect()
        })
        .collect();
    (0..dim)
        .map(|c| {
            let mean = rows.iter().map(|r| r[c]).sum::<f32>() / n as f32;
            (rows.iter().map(|r| (r[c] - mean).powi(2)).sum::<f32>() / (n - 1) as f32).sqrt()
        })
        .sum::<f32>()
        / dim as f32
}
