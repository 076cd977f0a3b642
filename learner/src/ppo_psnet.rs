//! Recurrent PPO on PS-Net with MOVE's losses: L = L_PPO + L_rec + L_contrast.
//!
//! [`PsNetPpo::update`] reads like [`crate::ppo::Ppo::update`]: a pre-update pass over every
//! env sequence (old means, values, the bootstrap values, z_hat_c for the collapse metric);
//! time-out bootstrap; GAE; then per epoch and minibatch of whole env sequences (the storage
//! gives the keep masks, the successor frames and each minibatch's own frame pools, so the
//! depth CNN runs once per unique frame): recompute the policy with the latent mean, the
//! value, the auxiliary losses; adaptive LR; the shared PPO terms; one backward; global clip;
//! Adam. Once per update it also measures the gradient norm each loss term puts on the
//! shared trunk (the standard-input encoder).
use crate::config::LearnerConfig;
use crate::optim::{Adam, host, read_grads};
use crate::ppo::{
    LossStats, OldPolicy, adapt_lr, gather, gaussian_kl, ppo_terms, proximal, tensor1, tensor2,
};
use crate::psnet::{
    AuxLosses, AuxTargets, LossWeights, Privileged, PsNet, PsNetConfig, collapse_metric,
};
use crate::rng::SplitMix64;
use crate::storage::{self, Batch, SensorBatch};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use gallop_proto::obs_spec::{FRAME_DIM, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use serde::Serialize;
use std::collections::BTreeMap;

/// What one update logs beyond PPO's terms.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PsNetStats {
    /// PPO's terms and diagnostics.
    pub ppo: LossStats,
    /// Auxiliary terms, means over minibatches: `kl`, `obs`, `vel`, `front`, `contrast`.
    pub aux: BTreeMap<String, f32>,
    /// Gradient norm each term puts on the standard-input encoder (first minibatch).
    pub trunk_grad_norm: BTreeMap<String, f32>,
    /// Mean per-channel std of the l2-normalised z_hat_c (healthy ~ 1/sqrt(z_c)).
    pub collapse: f32,
}

/// The PS-Net learner state.
#[derive(Debug)]
pub struct PsNetPpo {
    /// The network (autodiff device).
    pub net: PsNet,
    /// Adam state.
    pub adam: Adam,
    /// Current learning rate.
    pub lr: f64,
    /// PPO hyperparameters.
    pub cfg: LearnerConfig,
    /// Network sizes.
    pub psnet: PsNetConfig,
    /// Auxiliary loss weights (the ablations set some to 0).
    pub weights: LossWeights,
    /// Minibatch shuffling.
    pub rng: SplitMix64,
    /// Updates done.
    pub iteration: u64,
    /// The autodiff device.
    pub device: Device,
}

/// One minibatch of whole env sequences, as tensors.
#[derive(Clone)]
struct Seq {
    t: usize,
    hist: Tensor<2>,
    depth_pool: Tensor<3>,
    depth_index: Tensor<1, Int>,
    keep: Tensor<1>,
    h0: Tensor<2>,
    prv: Privileged,
    targets: AuxTargets,
}

/// The per-row PPO inputs of a minibatch.
#[derive(Clone)]
struct PpoRows {
    actions: Tensor<2>,
    old: OldPolicy,
    adv: Tensor<1>,
    ret: Tensor<1>,
    old_v: Tensor<1>,
}

impl PpoRows {
    /// The batch rows `rows` (indices `t * n + e`) with their old-policy log-probs and
    /// weights, advantages, returns and pre-update values.
    #[allow(clippy::too_many_arguments)]
    fn gather(
        b: &Batch,
        rows: &[usize],
        old: (&[f32], &[f32]),
        adv: &[f32],
        returns: &[f32],
        values: &[f32],
        d: &Device,
    ) -> Self {
        Self {
            actions: tensor2(gather(&b.actions, NUM_JOINTS, rows), rows.len(), NUM_JOINTS, d),
            old: OldPolicy {
                logp: tensor1(gather(old.0, 1, rows), d),
                weight: tensor1(gather(old.1, 1, rows), d),
            },
            adv: tensor1(gather(adv, 1, rows), d),
            ret: tensor1(gather(returns, 1, rows), d),
            old_v: tensor1(gather(values, 1, rows), d),
        }
    }
}

fn int1(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

impl PsNetPpo {
    /// A fresh learner.
    pub fn new(
        cfg: LearnerConfig,
        psnet: PsNetConfig,
        weights: LossWeights,
        device: Device,
    ) -> Self {
        device.seed(cfg.seed);
        Self {
            net: PsNet::new(&psnet, &device),
            adam: Adam::default(),
            lr: cfg.learning_rate,
            rng: SplitMix64::new(cfg.seed),
            iteration: 0,
            device,
            cfg,
            psnet,
            weights,
        }
    }

    /// The minibatch tensors of `envs` (on `device`); `keep` and the successor frames come
    /// from the storage.
    fn sequences(
        &self,
        b: &Batch,
        s: &SensorBatch,
        envs: &[usize],
        keep: &[f32],
        next: &(Vec<f32>, Vec<f32>),
        device: &Device,
    ) -> Seq {
        let (t, n) = (b.t, b.n);
        let m = envs.len();
        let [h, w] = s.depth_hw;
        let c = s.cube_res;
        let rows = || (0..t).flat_map(move |st| envs.iter().map(move |&e| st * n + e));
        let (dpool, didx) = storage::local_pool(&s.depth_frames, h * w, &s.depth_index, rows());
        let (cpool, cidx) = storage::local_pool(&s.cube_frames, 5 * c * c, &s.cube_index, rows());
        let g = self.psnet.gru;
        let h0 = if b.state_dim == g {
            storage::gather_envs(&b.state0, g, 1, n, envs)
        } else {
            vec![0.0; m * g]
        };
        let prv = storage::gather_envs(&b.privileged, PRIVILEGED_OBS_DIM, t, n, envs);
        let velocity: Vec<f32> = prv
            .chunks(PRIVILEGED_OBS_DIM)
            .flat_map(|r| r[FRAME_DIM..FRAME_DIM + 3].to_vec())
            .collect();
        let cube_frames = cpool.len() / (5 * c * c);
        let cube_pool =
            Tensor::<4>::from_data(TensorData::new(cpool, [cube_frames, 5, c, c]), device);
        let cube_index = int1(cidx, device);
        let front = cube_pool
            .clone()
            .narrow(1, 0, 1)
            .reshape([cube_frames, c * c])
            .select(0, cube_index.clone());
        let targets = AuxTargets {
            next_frame: tensor2(
                storage::gather_envs(&next.0, FRAME_DIM, t, n, envs),
                t * m,
                FRAME_DIM,
                device,
            ),
            next_mask: tensor1(storage::gather_envs(&next.1, 1, t, n, envs), device),
            velocity: tensor2(velocity, t * m, 3, device),
            front,
        };
        let frames = dpool.len() / (h * w);
        Seq {
            t,
            hist: tensor2(
                storage::gather_envs(&b.obs, POLICY_OBS_DIM, t, n, envs),
                t * m,
                POLICY_OBS_DIM,
                device,
            ),
            depth_pool: Tensor::from_data(TensorData::new(dpool, [frames, h, w]), device),
            depth_index: int1(didx, device),
            keep: tensor1(storage::gather_envs(keep, 1, t, n, envs), device),
            h0: tensor2(h0, m, g, device),
            prv: Privileged {
                s: tensor2(prv, t * m, PRIVILEGED_OBS_DIM, device),
                cube_pool,
                cube_index,
                foot: tensor2(
                    storage::gather_envs(&s.foot, s.foot_dim, t, n, envs),
                    t * m,
                    s.foot_dim,
                    device,
                ),
            },
            targets,
        }
    }

    /// The forward of one minibatch: (new means, PPO terms, auxiliary losses).
    fn forward(&self, q: Seq, r: PpoRows) -> (Tensor<2>, crate::ppo::PpoTerms, AuxLosses) {
        let tokens = self.net.encode_depth_pool(q.depth_pool, q.depth_index);
        let (lat, _) = self.net.encode(q.hist.clone(), tokens, q.h0, q.keep, q.t);
        let mu = self.net.act(q.hist, &lat);
        let value = self.net.critic.forward(&q.prv);
        let terms = ppo_terms(
            mu.clone(),
            self.net.log_std(),
            r.actions,
            r.old,
            r.adv,
            value,
            r.old_v,
            r.ret,
            &self.cfg,
        );
        let aux = self.net.aux_losses(&lat, &q.targets, &q.prv, &self.weights);
        (mu, terms, aux)
    }

    /// One update on `batch` (which must carry sensor frames).
    pub fn update(&mut self, batch: &Batch) -> Result<PsNetStats, String> {
        let s = batch
            .sensors
            .as_ref()
            .ok_or("the PS-Net learner needs sensor frames in the batch (env.sensors.enabled)")?;
        let cfg = self.cfg.clone();
        let (t, n) = (batch.t, batch.n);
        let keep = storage::episode_keep(&batch.dones, t, n);
        let next = storage::next_frames(batch);
        // Pre-update pass, env group by env group: old means, values, z_hat_c.
        let valid = self.net.valid();
        let vd = valid.log_std.val().device();
        let (mut old_mu, mut values, mut zc) =
            (vec![0.0; t * n * NUM_JOINTS], vec![0.0; t * n], Vec::new());
        let group = 16;
        for g0 in (0..n).step_by(group) {
            let envs: Vec<usize> = (g0..(g0 + group).min(n)).collect();
            let m = envs.len();
            let q = self.sequences(batch, s, &envs, &keep, &next, &vd);
            let tokens = valid.encode_depth_pool(q.depth_pool, q.depth_index);
            let (lat, _) = valid.encode(q.hist.clone(), tokens, q.h0, q.keep, t);
            let mu = host(valid.act(q.hist, &lat));
            let v = host(valid.critic.forward(&q.prv));
            zc.extend(host(lat.z_c));
            for st in 0..t {
                for (j, &e) in envs.iter().enumerate() {
                    let (src, dst) = (st * m + j, st * n + e);
                    old_mu[dst * NUM_JOINTS..(dst + 1) * NUM_JOINTS]
                        .copy_from_slice(&mu[src * NUM_JOINTS..(src + 1) * NUM_JOINTS]);
                    values[dst] = v[src];
                }
            }
        }
        // Bootstrap values after the last step: s_T with the cube map and foot depth of row T.
        let last_cube: Vec<f32> = (0..n).flat_map(|e| s.cube(t * n + e).to_vec()).collect();
        let c = s.cube_res;
        let last_values = host(valid.critic.forward(&Privileged::unpooled(
            tensor2(batch.last_privileged.clone(), n, PRIVILEGED_OBS_DIM, &vd),
            Tensor::from_data(TensorData::new(last_cube, [n, 5, c, c]), &vd),
            tensor2(s.foot[t * n * s.foot_dim..].to_vec(), n, s.foot_dim, &vd),
        )));
        let old_log_std = host(self.net.log_std());
        let (old_logp, weight, off_policy) =
            proximal(&batch.actions, &batch.log_probs, &old_mu, &old_log_std, &cfg);
        let mut rewards = batch.rewards.clone();
        storage::bootstrap_timeouts(&mut rewards, &values, &batch.timeouts, cfg.gamma);
        let (mut adv, returns) = storage::compute_gae(
            storage::Gae { gamma: cfg.gamma, lam: cfg.lam },
            &rewards,
            &values,
            &batch.dones,
            &last_values,
            t,
            n,
        );
        storage::normalize(&mut adv);

        let mut st =
            PsNetStats { collapse: collapse_metric(&zc, self.psnet.z_c), ..Default::default() };
        st.ppo.explained_variance = crate::ppo::explained_variance(&values, &returns);
        st.ppo.off_policy = off_policy;
        st.ppo.mean_return = returns.iter().sum::<f32>() / returns.len() as f32;
        let mut count = 0usize;
        for _epoch in 0..cfg.num_learning_epochs {
            let perm = self.rng.permutation(n);
            for envs in storage::minibatches(&perm, cfg.num_mini_batches.min(n)) {
                let d = self.device.clone();
                let q = self.sequences(batch, s, envs, &keep, &next, &d);
                let rows: Vec<usize> =
                    (0..t).flat_map(|st| envs.iter().map(move |&e| st * n + e)).collect();
                let b = rows.len();
                let pr = PpoRows::gather(
                    batch,
                    &rows,
                    (&old_logp, &weight),
                    &adv,
                    &returns,
                    &values,
                    &d,
                );
                if count == 0 {
                    // A few envs are enough to see which term pulls on the trunk.
                    let few: Vec<usize> = envs.iter().copied().take(8).collect();
                    let fr: Vec<usize> =
                        (0..t).flat_map(|st| few.iter().map(move |&e| st * n + e)).collect();
                    let fq = self.sequences(batch, s, &few, &keep, &next, &d);
                    let fp = PpoRows::gather(
                        batch,
                        &fr,
                        (&old_logp, &weight),
                        &adv,
                        &returns,
                        &values,
                        &d,
                    );
                    st.trunk_grad_norm = self.trunk_norms(&fq, &fp);
                }
                let (mu, terms, aux) = self.forward(q, pr);
                let kl = gaussian_kl(
                    &gather(&old_mu, NUM_JOINTS, &rows),
                    &old_log_std,
                    &host(mu.detach()),
                    &host(self.net.log_std().detach()),
                );
                self.lr = adapt_lr(self.lr, kl, &cfg);
                st.ppo.learning_rate_max = st.ppo.learning_rate_max.max(self.lr);
                let loss = terms.loss(&cfg) + aux.total(&self.weights);

                let grads = GradientsParams::from_grads(loss.backward(), &self.net);
                let (net, norm) =
                    self.adam.step(self.net.clone(), grads, self.lr, cfg.max_grad_norm);
                self.net = net;

                let r = host(terms.ratio.detach());
                st.ppo.clip_fraction +=
                    r.iter().filter(|x| (*x - 1.0).abs() > cfg.clip_param).count() as f32
                        / b as f32;
                st.ppo.surrogate += terms.surrogate.into_scalar::<f32>();
                st.ppo.value += terms.value.into_scalar::<f32>();
                st.ppo.entropy += terms.entropy.into_scalar::<f32>();
                st.ppo.total += loss.into_scalar::<f32>();
                st.ppo.kl += kl;
                st.ppo.grad_norm += norm;
                for (k, v) in aux_terms(&aux) {
                    *st.aux.entry(k.into()).or_default() += v.into_scalar::<f32>();
                }
                count += 1;
            }
        }
        let c = count.max(1) as f32;
        for x in [
            &mut st.ppo.surrogate,
            &mut st.ppo.value,
            &mut st.ppo.entropy,
            &mut st.ppo.total,
            &mut st.ppo.kl,
            &mut st.ppo.clip_fraction,
            &mut st.ppo.grad_norm,
        ] {
            *x /= c;
        }
        st.aux.values_mut().for_each(|v| *v /= c);
        st.ppo.learning_rate = self.lr;
        st.ppo.action_std =
            host(self.net.log_std()).iter().map(|l| l.exp()).sum::<f32>() / NUM_JOINTS as f32;
        self.iteration += 1;
        Ok(st)
    }

    /// The gradient norm each term (PPO surrogate and every auxiliary term) puts on the
    /// standard-input encoder: burn keeps no graph after a backward, so one forward and one
    /// backward per term, on a few envs.
    fn trunk_norms(&self, q: &Seq, r: &PpoRows) -> BTreeMap<String, f32> {
        let mut out = BTreeMap::new();
        let w = &self.weights;
        for (name, weight) in [
            ("ppo", 1.0),
            ("kl", w.kl),
            ("obs", w.obs),
            ("vel", w.vel),
            ("front", w.front),
            ("contrast", w.contrast),
        ] {
            if weight == 0.0 {
                // Switched off (an ablation): it puts nothing on the trunk.
                out.insert(name.to_string(), 0.0);
                continue;
            }
            let (_, terms, aux) = self.forward(q.clone(), r.clone());
            let term = if name == "ppo" {
                terms.surrogate
            } else {
                aux_terms(&aux).into_iter().find(|(k, _)| *k == name).expect("named term").1
            };
            let grads = GradientsParams::from_grads(term.backward(), &self.net);
            let sq: f32 = read_grads(&self.net.encoder, &grads)
                .iter()
                .flatten()
                .flat_map(|g| g.iter())
                .map(|x| x * x)
                .sum();
            out.insert(name.to_string(), sq.sqrt());
        }
        out
    }
}

fn aux_terms(a: &AuxLosses) -> Vec<(&'static str, Tensor<1>)> {
    vec![
        ("kl", a.kl.clone()),
        ("obs", a.obs.clone()),
        ("vel", a.vel.clone()),
        ("front", a.front.clone()),
        ("contrast", a.contrast.clone()),
    ]
}
