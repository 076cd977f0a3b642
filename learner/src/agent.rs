//! The learner the config picks (`learner.network`): the MLP actor-critic ("mlp", plain PPO:
//! the `baseline` ablation) or PS-Net ("psnet", MOVE). One enum, so the runner and the
//! checkpoint treat both alike; each side keeps its own update.
use crate::config::{LearnerConfig, Network};
use crate::export::export_onnx;
use crate::export_psnet::export_psnet_onnx;
use crate::optim::{Adam, HostParams, read_params, write_params};
use crate::ppo::{LossStats, Ppo};
use crate::ppo_psnet::{PsNetPpo, PsNetStats};
use crate::rng::SplitMix64;
use crate::storage::Batch;
use burn::tensor::Device;
use gallop_proto::pb::Manifest;

/// The learner state.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // One per learner, never in a collection.
pub enum Agent {
    /// MLP actor-critic, PPO.
    Mlp(Ppo),
    /// PS-Net, recurrent PPO with the MOVE losses.
    PsNet(PsNetPpo),
}

impl Agent {
    /// A fresh learner for `cfg`.
    pub fn new(cfg: LearnerConfig, device: Device) -> Self {
        match cfg.network {
            Network::Psnet => Agent::PsNet(PsNetPpo::new(
                cfg.clone(),
                cfg.psnet.clone(),
                cfg.losses.clone(),
                device,
            )),
            Network::Mlp => Agent::Mlp(Ppo::new(cfg, device)),
        }
    }

    /// Hyperparameters.
    pub fn cfg(&self) -> &LearnerConfig {
        match self {
            Agent::Mlp(p) => &p.cfg,
            Agent::PsNet(p) => &p.cfg,
        }
    }

    /// Updates done.
    pub fn iteration(&self) -> u64 {
        match self {
            Agent::Mlp(p) => p.iteration,
            Agent::PsNet(p) => p.iteration,
        }
    }

    /// Current learning rate.
    pub fn lr(&self) -> f64 {
        match self {
            Agent::Mlp(p) => p.lr,
            Agent::PsNet(p) => p.lr,
        }
    }

    /// One update; PS-Net also returns its auxiliary terms and diagnostics.
    pub fn update(&mut self, batch: &Batch) -> Result<(LossStats, Option<PsNetStats>), String> {
        match self {
            Agent::Mlp(p) => Ok((p.update(batch)?, None)),
            Agent::PsNet(p) => {
                let st = p.update(batch)?;
                Ok((st.ppo.clone(), Some(st)))
            }
        }
    }

    /// The deployable snapshot.
    pub fn export(&self, manifest: &Manifest) -> Vec<u8> {
        match self {
            Agent::Mlp(p) => {
                export_onnx(&p.model, p.cfg.normalize_observations.then_some(&p.obs_norm), manifest)
            }
            Agent::PsNet(p) => export_psnet_onnx(&p.net, manifest),
        }
    }

    /// Parameters, Adam, learning rate, RNG and iteration (the checkpoint's common part).
    pub(crate) fn parts(&self) -> (HostParams, &Adam, f64, SplitMix64, u64) {
        match self {
            Agent::Mlp(p) => (read_params(&p.model), &p.adam, p.lr, p.rng, p.iteration),
            Agent::PsNet(p) => (read_params(&p.net), &p.adam, p.lr, p.rng, p.iteration),
        }
    }

    /// Restores the common part into a fresh learner; errors name what does not fit.
    pub(crate) fn restore(
        &mut self,
        params: HostParams,
        adam: Adam,
        lr: f64,
        rng: SplitMix64,
        iteration: u64,
    ) -> Result<(), String> {
        let fresh = self.parts().0.shapes;
        if fresh != params.shapes {
            return Err(format!(
                "network shapes {:?} differ from the config's {:?}",
                params.shapes, fresh
            ));
        }
        match self {
            Agent::Mlp(p) => {
                p.model = write_params(p.model.clone(), &params);
                (p.adam, p.lr, p.rng, p.iteration) = (adam, lr, rng, iteration);
            }
            Agent::PsNet(p) => {
                p.net = write_params(p.net.clone(), &params);
                (p.adam, p.lr, p.rng, p.iteration) = (adam, lr, rng, iteration);
            }
        }
        Ok(())
    }
}
