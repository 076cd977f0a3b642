//! PPO (rsl_rl's algorithm, CleanRL's legibility).
//!
//! [`Ppo::update`] reads top to bottom: normalise inputs; values of the batch; bootstrap
//! time-outs; GAE; the old policy the ratio is taken against ([`proximal`]); then per epoch
//! and minibatch: recompute log-probs and values, adapt the
//! learning rate from the KL to the pre-update policy, clipped surrogate + clipped value
//! loss - entropy bonus (one line, every coefficient visible), global grad clip, Adam.
use crate::config::{LearnerConfig, ProximalPolicy, Schedule};
use crate::model::{ActorCritic, Normalizer};
use crate::optim::{Adam, host};
use crate::rng::SplitMix64;
use crate::storage::{self, Batch};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use gallop_proto::mirror::Mirror;
use gallop_proto::obs_spec::{
    FRAME_DIM, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM, extend_newest_frames,
};
use serde::Serialize;
use std::borrow::Cow;

pub use gallop_proto::action::HALF_LOG_2PI;

/// One minibatch's PPO terms (each `[1]`), and the probability ratio for the clip fraction.
pub struct PpoTerms {
    /// Clipped surrogate: max(-A r, -A clip(r, 1 ± ε)), mean.
    pub surrogate: Tensor<1>,
    /// Value loss, clipped around the pre-update value (rsl_rl) or plain.
    pub value: Tensor<1>,
    /// Entropy of the diagonal Gaussian.
    pub entropy: Tensor<1>,
    /// π(a|s) / π_old(a|s).
    pub ratio: Tensor<1>,
}

impl PpoTerms {
    /// surrogate + value_loss_coef · value − entropy_coef · entropy.
    pub fn loss(&self, cfg: &LearnerConfig) -> Tensor<1> {
        self.surrogate.clone() + self.value.clone() * cfg.value_loss_coef
            - self.entropy.clone() * cfg.entropy_coef
    }
}

/// The "old" side of PPO's ratio for each row of a minibatch (see [`proximal`]).
#[derive(Clone)]
pub struct OldPolicy {
    /// log π_old(a|s), `[B]`.
    pub logp: Tensor<1>,
    /// The weight of each row's surrogate, `[B]`: π_prox / π_behaviour (capped) when the
    /// clip is taken around the pre-update policy, else 1.
    pub weight: Tensor<1>,
}

/// PPO's terms from the new means `mu [B, 12]`, `log_std [12]`, values `[B]` and the
/// batch's actions, old-policy log-probs and weights, advantages, pre-update values and
/// returns.
#[allow(clippy::too_many_arguments)]
pub fn ppo_terms(
    mu: Tensor<2>,
    log_std: Tensor<1>,
    actions: Tensor<2>,
    old: OldPolicy,
    adv: Tensor<1>,
    value: Tensor<1>,
    old_v: Tensor<1>,
    ret: Tensor<1>,
    cfg: &LearnerConfig,
) -> PpoTerms {
    let b = mu.dims()[0];
    // log π(a|s) = Σ_j [-(a - μ)² / (2σ²) - log σ - ln(2π)/2]
    let ls = log_std.clone().unsqueeze::<2>().expand([b, NUM_JOINTS]);
    let z = (actions - mu) / ls.clone().exp();
    let logp = (z.clone() * z * (-0.5) - ls - HALF_LOG_2PI).sum_dim(1).reshape([b]);
    let ratio = (logp - old.logp).exp();
    // Clipped surrogate: w · max(-A r, -A clip(r, 1 ± ε)).
    let surrogate = ((adv.clone().neg() * ratio.clone())
        .max_pair(adv.neg() * ratio.clone().clamp(1.0 - cfg.clip_param, 1.0 + cfg.clip_param))
        * old.weight)
        .mean();
    // Value loss, clipped around the pre-update value.
    let value = if cfg.use_clipped_value_loss {
        let clipped =
            old_v.clone() + (value.clone() - old_v).clamp(-cfg.clip_param, cfg.clip_param);
        let a = (value - ret.clone()).powi_scalar(2);
        let c = (clipped - ret).powi_scalar(2);
        a.max_pair(c).mean()
    } else {
        (value - ret).powi_scalar(2).mean()
    };
    // Entropy of the diagonal Gaussian: Σ_j (log σ_j + 1/2 + ln(2π)/2).
    let entropy = (log_std + 0.5 + HALF_LOG_2PI).sum();
    PpoTerms { surrogate, value, entropy, ratio }
}

/// rsl_rl's adaptive learning rate: /1.5 above twice the desired KL, x1.5 below half of it.
pub fn adapt_lr(lr: f64, kl: f32, cfg: &LearnerConfig) -> f64 {
    if cfg.schedule != Schedule::Adaptive {
        return lr;
    }
    if kl > 2.0 * cfg.desired_kl as f32 {
        (lr / 1.5).max(cfg.lr_bounds[0])
    } else if kl > 0.0 && kl < cfg.desired_kl as f32 / 2.0 {
        (lr * 1.5).min(cfg.lr_bounds[1])
    } else {
        lr
    }
}

/// The action density (`gallop_proto::action`) of each row of `actions` (`[B, 12]` flattened) under means `mu`
/// (same layout) and per-joint `log_std`.
pub fn gaussian_log_prob(actions: &[f32], mu: &[f32], log_std: &[f32]) -> Vec<f32> {
    actions
        .chunks_exact(NUM_JOINTS)
        .zip(mu.chunks_exact(NUM_JOINTS))
        .map(|(a, m)| gallop_proto::action::gaussian_log_prob(a, m, log_std))
        .collect()
}

/// The old policy of every batch row, per `cfg.proximal_policy`: the log-probs PPO's ratio
/// is taken against and each row's surrogate weight; and the mean |π_prox / π_b - 1|, how
/// far the behaviour policy was from the pre-update one.
///
/// - "behaviour" (rsl_rl, where the two are the same policy): the actors' log-probs, weight 1.
/// - "pre_update" (decoupled PPO, Hilton et al. 2021): the pre-update policy's log-probs
///   (`old_mu`, `old_log_std`), weighted by π_prox / π_b capped at `behaviour_weight_max`.
///   With actors a version behind (policy lag) and the observation normaliser moving between
///   versions, the behaviour log-probs put many rows outside the clip before the first step
///   (a clip fraction of ~0.5 on flat ground); against the pre-update policy the clip
///   measures this update's own move, as PPO intends, and the weight corrects for the lag.
pub fn proximal(
    actions: &[f32],
    behaviour_logp: &[f32],
    old_mu: &[f32],
    old_log_std: &[f32],
    cfg: &LearnerConfig,
) -> (Vec<f32>, Vec<f32>, f32) {
    let prox = gaussian_log_prob(actions, old_mu, old_log_std);
    let ratio: Vec<f32> = prox.iter().zip(behaviour_logp).map(|(p, b)| (p - b).exp()).collect();
    let off_policy =
        ratio.iter().map(|r| (r - 1.0).abs() as f64).sum::<f64>() / ratio.len().max(1) as f64;
    if cfg.proximal_policy == ProximalPolicy::Behaviour {
        return (behaviour_logp.to_vec(), vec![1.0; behaviour_logp.len()], off_policy as f32);
    }
    (prox, ratio.iter().map(|r| r.min(cfg.behaviour_weight_max)).collect(), off_policy as f32)
}

/// Means of every loss term and diagnostic over one update.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct LossStats {
    /// Clipped surrogate loss (policy).
    pub surrogate: f32,
    /// (Clipped) value loss.
    pub value: f32,
    /// Entropy of the action distribution.
    pub entropy: f32,
    /// Total loss.
    pub total: f32,
    /// Mean KL(old || new) over minibatches.
    pub kl: f32,
    /// Fraction of samples with |ratio - 1| > ε.
    pub clip_fraction: f32,
    /// 1 - Var[R - V] / Var[R] of the pre-update values.
    pub explained_variance: f32,
    /// Mean pre-clip global gradient norm.
    pub grad_norm: f32,
    /// Learning rate after the update.
    pub learning_rate: f64,
    /// The largest learning rate a minibatch stepped with: the adaptive rule moves the rate
    /// every minibatch (up while the KL is small, down once it overshoots), so the value after
    /// the update alone hides how far it ramped.
    pub learning_rate_max: f64,
    /// Mean |π_prox / π_behaviour - 1| over the batch (0 when the actors ran the pre-update
    /// policy with the same normaliser).
    pub off_policy: f32,
    /// Mean action standard deviation.
    pub action_std: f32,
    /// Mean return target.
    pub mean_return: f32,
    /// Mirror loss: mean squared gap between π(mirror(s)) and mirror(π(s)) (0 when off).
    pub symmetry: f32,
}

/// Learner state: network, optimiser, schedule, normalisers, RNG.
#[derive(Debug)]
pub struct Ppo {
    /// The network (on an autodiff device).
    pub model: ActorCritic,
    /// Adam state.
    pub adam: Adam,
    /// Current learning rate (adaptive).
    pub lr: f64,
    /// Hyperparameters.
    pub cfg: LearnerConfig,
    /// Policy-observation statistics.
    pub obs_norm: Normalizer,
    /// Privileged-observation statistics.
    pub priv_norm: Normalizer,
    /// Minibatch shuffling.
    pub rng: SplitMix64,
    /// Updates done.
    pub iteration: u64,
    /// The autodiff device.
    pub device: Device,
    /// The left-right mirror of the actor's input rows, for the mirror loss
    /// (`learner.symmetry_coef`); set by the runner ([`actor_mirror`]), not checkpointed.
    pub mirror: Option<Mirror>,
}

/// The left-right mirror of the MLP actor's input: its history frames, then the terrain
/// scan's mirror (`scan`, which a teacher must have).
pub fn actor_mirror(cfg: &LearnerConfig, scan: Option<&Mirror>) -> Result<Mirror, String> {
    let history = Mirror::history(cfg.history_frames);
    match (cfg.scan_dim, scan) {
        (0, _) => Ok(history),
        (d, Some(m)) if m.len() == d => Ok(Mirror::concat(&[history, m.clone()])),
        (d, _) => Err(format!(
            "learner.symmetry_coef: the {d}-value terrain scan has no left-right mirror (env.scan.y must be [-a, a])"
        )),
    }
}

pub(crate) fn tensor2(v: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [rows, cols]), device)
}

pub(crate) fn tensor1(v: Vec<f32>, device: &Device) -> Tensor<1> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

pub(crate) fn gather(src: &[f32], dim: usize, idx: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(idx.len() * dim);
    for &i in idx {
        out.extend_from_slice(&src[i * dim..(i + 1) * dim]);
    }
    out
}

/// The CPU autodiff device (burn's flex backend), [`crate::device::cpu`].
pub fn default_device() -> Device {
    crate::device::cpu()
}

impl Ppo {
    /// A fresh learner.
    pub fn new(cfg: LearnerConfig, device: Device) -> Self {
        device.seed(cfg.seed);
        let (actor_dim, critic_dim) =
            (cfg.history_frames * FRAME_DIM + cfg.scan_dim, PRIVILEGED_OBS_DIM + cfg.scan_dim);
        let model = ActorCritic::new(actor_dim, critic_dim, NUM_JOINTS, &cfg, &device);
        Self {
            model,
            adam: Adam::default(),
            lr: cfg.learning_rate,
            rng: SplitMix64::new(cfg.seed),
            obs_norm: Normalizer::new(actor_dim),
            priv_norm: Normalizer::new(critic_dim),
            iteration: 0,
            device,
            cfg,
            mirror: None,
        }
    }

    /// Values per row of the actor's observation: the newest `history_frames` frames.
    pub fn obs_dim(&self) -> usize {
        self.cfg.history_frames * FRAME_DIM
    }

    /// Values per row of the actor's input: the observation, then a teacher's terrain scan.
    pub fn actor_dim(&self) -> usize {
        self.obs_dim() + self.cfg.scan_dim
    }

    /// Values per row of the critic's input: s_t = [o_t, v_t], then a teacher's terrain scan.
    pub fn critic_dim(&self) -> usize {
        PRIVILEGED_OBS_DIM + self.cfg.scan_dim
    }

    /// The actor's input of each row of `obs` (whole histories, `POLICY_OBS_DIM` each) with
    /// its `scan` row after it: `obs` itself when the actor reads the whole history and no
    /// scan.
    fn actor_input<'a>(&self, obs: &'a [f32], scan: &[f32]) -> Cow<'a, [f32]> {
        if self.obs_dim() == POLICY_OBS_DIM && self.cfg.scan_dim == 0 {
            return Cow::Borrowed(obs);
        }
        let mut out = Vec::with_capacity(obs.len() / POLICY_OBS_DIM * self.obs_dim());
        extend_newest_frames(&mut out, obs, self.obs_dim());
        Cow::Owned(with_scan(&out, self.obs_dim(), scan, self.cfg.scan_dim))
    }

    /// Forward without gradients, in chunks: (means `[B, 12]`, values `[B]`).
    fn evaluate(&self, obs: &[f32], privileged: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (od, pd) = (self.actor_dim(), self.critic_dim());
        let m = self.model.valid();
        let device = m.log_std.val().device();
        let b = privileged.len() / pd;
        let (mut mu, mut v) = (Vec::new(), Vec::new());
        for s in (0..b).step_by(4096) {
            let e = (s + 4096).min(b);
            if !obs.is_empty() {
                mu.extend(host(m.act(tensor2(obs[s * od..e * od].to_vec(), e - s, od, &device))));
            }
            v.extend(host(m.value(tensor2(
                privileged[s * pd..e * pd].to_vec(),
                e - s,
                pd,
                &device,
            ))));
        }
        (mu, v)
    }

    /// One PPO update on `batch`; then the normalisers absorb the batch. An error when the
    /// batch's terrain scan is not the size the learner reads.
    pub fn update(&mut self, batch: &Batch) -> Result<LossStats, String> {
        let cfg = self.cfg.clone();
        let n = batch.len();
        // Inputs, normalised with the statistics the behaviour policy used.
        if batch.scan_dim != cfg.scan_dim {
            return Err(format!(
                "the chunks carry a {}-value terrain scan, learner.scan_dim is {}",
                batch.scan_dim, cfg.scan_dim
            ));
        }
        let (od, pd) = (self.actor_dim(), self.critic_dim());
        let raw_obs = self.actor_input(&batch.obs, &batch.scan);
        let mut obs = raw_obs.to_vec();
        let raw_prv = with_scan(&batch.privileged, PRIVILEGED_OBS_DIM, &batch.scan, cfg.scan_dim);
        let mut prv = raw_prv.clone();
        let mut last_prv =
            with_scan(&batch.last_privileged, PRIVILEGED_OBS_DIM, &batch.last_scan, cfg.scan_dim);
        if cfg.normalize_observations {
            self.obs_norm.apply(&mut obs);
            self.priv_norm.apply(&mut prv);
            self.priv_norm.apply(&mut last_prv);
        }
        // Pre-update policy and values (the "old" side of ratio, KL and value clip).
        // The mirror loss's inputs: every row mirrored, then normalised like the rows.
        let mirrored = match (&self.mirror, cfg.symmetry_coef > 0.0) {
            (Some(m), true) => {
                let mut x = m.apply(&raw_obs);
                if cfg.normalize_observations {
                    self.obs_norm.apply(&mut x);
                }
                Some(x)
            }
            (None, true) => return Err("learner.symmetry_coef > 0 but no mirror was set".into()),
            _ => None,
        };
        let action_mirror = Mirror::joints();
        let (old_mu, values) = self.evaluate(&obs, &prv);
        let (_, last_values) = self.evaluate(&[], &last_prv);
        let old_log_std = host(self.model.log_std());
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
            batch.t,
            batch.n,
        );
        storage::normalize(&mut adv);

        let mut st = LossStats {
            explained_variance: explained_variance(&values, &returns),
            mean_return: returns.iter().sum::<f32>() / n as f32,
            off_policy,
            ..Default::default()
        };
        let mut count = 0usize;
        for _epoch in 0..cfg.num_learning_epochs {
            let perm = self.rng.permutation(n);
            for mb in storage::minibatches(&perm, cfg.num_mini_batches) {
                let b = mb.len();
                let d = &self.device;
                let obs_t = tensor2(gather(&obs, od, mb), b, od, d);
                let prv_t = tensor2(gather(&prv, pd, mb), b, pd, d);
                let act_t = tensor2(gather(&batch.actions, NUM_JOINTS, mb), b, NUM_JOINTS, d);
                let old = OldPolicy {
                    logp: tensor1(gather(&old_logp, 1, mb), d),
                    weight: tensor1(gather(&weight, 1, mb), d),
                };
                let adv_t = tensor1(gather(&adv, 1, mb), d);
                let ret_t = tensor1(gather(&returns, 1, mb), d);
                let old_v = tensor1(gather(&values, 1, mb), d);

                let mu = self.model.act(obs_t);
                let value = self.model.value(prv_t);
                let log_std = self.model.log_std();

                // Adaptive learning rate from the analytic KL(old || new).
                let mu_host = host(mu.clone().detach());
                let kl = gaussian_kl(
                    &gather(&old_mu, NUM_JOINTS, mb),
                    &old_log_std,
                    &mu_host,
                    &host(log_std.clone().detach()),
                );
                self.lr = adapt_lr(self.lr, kl, &cfg);
                st.learning_rate_max = st.learning_rate_max.max(self.lr);

                let terms = ppo_terms(mu, log_std, act_t, old, adv_t, value, old_v, ret_t, &cfg);
                let mut loss = terms.loss(&cfg);
                // The mirror loss on the first `symmetry_fraction` of the (shuffled)
                // minibatch: π(mirror(s)) pulled toward mirror(π(s)), the target held fixed.
                if let Some(m) = &mirrored {
                    let k = ((b as f32 * cfg.symmetry_fraction).ceil() as usize).clamp(1, b);
                    let mu_m = self.model.act(tensor2(gather(m, od, &mb[..k]), k, od, d));
                    let target =
                        tensor2(action_mirror.apply(&mu_host[..k * NUM_JOINTS]), k, NUM_JOINTS, d);
                    let sym = (mu_m - target).powi_scalar(2).mean();
                    st.symmetry += sym.clone().into_scalar::<f32>();
                    loss = loss + sym * cfg.symmetry_coef;
                }
                let (surr, value_loss, entropy, ratio) =
                    (terms.surrogate, terms.value, terms.entropy, terms.ratio);

                let grads = GradientsParams::from_grads(loss.backward(), &self.model);
                let (model, norm) =
                    self.adam.step(self.model.clone(), grads, self.lr, cfg.max_grad_norm);
                self.model = model;

                let r = host(ratio.detach());
                st.clip_fraction += r.iter().filter(|x| (*x - 1.0).abs() > cfg.clip_param).count()
                    as f32
                    / b as f32;
                st.surrogate += surr.into_scalar::<f32>();
                st.value += value_loss.into_scalar::<f32>();
                st.entropy += entropy.into_scalar::<f32>();
                st.total += loss.into_scalar::<f32>();
                st.kl += kl;
                st.grad_norm += norm;
                count += 1;
            }
        }
        let c = count as f32;
        st.surrogate /= c;
        st.value /= c;
        st.entropy /= c;
        st.total /= c;
        st.kl /= c;
        st.clip_fraction /= c;
        st.grad_norm /= c;
        st.symmetry /= c;
        st.learning_rate = self.lr;
        st.action_std =
            host(self.model.log_std()).iter().map(|l| l.exp()).sum::<f32>() / NUM_JOINTS as f32;
        if cfg.normalize_observations {
            self.obs_norm.update(&raw_obs);
            self.priv_norm.update(&raw_prv);
        }
        self.iteration += 1;
        Ok(st)
    }
}

/// Rows of `a` (`da` values each) with the matching rows of `b` (`db` each) after them; `a`
/// itself when `db` is 0.
pub fn with_scan(a: &[f32], da: usize, b: &[f32], db: usize) -> Vec<f32> {
    if db == 0 {
        return a.to_vec();
    }
    let rows = a.len() / da;
    let mut out = Vec::with_capacity(rows * (da + db));
    for r in 0..rows {
        out.extend_from_slice(&a[r * da..(r + 1) * da]);
        out.extend_from_slice(&b[r * db..(r + 1) * db]);
    }
    out
}

/// Mean over rows of KL(N(μ_old, σ_old) || N(μ, σ)), summed over the 12 joints.
pub fn gaussian_kl(old_mu: &[f32], old_log_std: &[f32], mu: &[f32], log_std: &[f32]) -> f32 {
    let rows = mu.len() / NUM_JOINTS;
    let mut kl = 0.0f64;
    for r in 0..rows {
        for j in 0..NUM_JOINTS {
            let (so, s) = (old_log_std[j].exp(), log_std[j].exp());
            let dm = old_mu[r * NUM_JOINTS + j] - mu[r * NUM_JOINTS + j];
            kl +=
                ((log_std[j] - old_log_std[j]) + (so * so + dm * dm) / (2.0 * s * s) - 0.5) as f64;
        }
    }
    (kl / rows.max(1) as f64) as f32
}

/// 1 - Var[y - ŷ] / Var[y].
pub fn explained_variance(pred: &[f32], target: &[f32]) -> f32 {
    let var = |x: &dyn Fn(usize) -> f32| {
        let n = pred.len() as f64;
        let m = (0..pred.len()).map(|i| x(i) as f64).sum::<f64>() / n;
        (0..pred.len()).map(|i| (x(i) as f64 - m).powi(2)).sum::<f64>() / n
    };
    let vy = var(&|i| target[i]);
    if vy <= 0.0 {
        return 0.0;
    }
    (1.0 - var(&|i| target[i] - pred[i]) / vy) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kl_zero_for_identical_and_known_shift() {
        let mu = vec![0.3f32; 24];
        let ls = vec![-0.5f32; 12];
        assert!(gaussian_kl(&mu, &ls, &mu, &ls).abs() < 1e-6);
        // Unit std, mean shifted by 1 in every joint: KL = 12 * 1/2.
        let shifted: Vec<f32> = mu.iter().map(|m| m + 1.0).collect();
        assert!((gaussian_kl(&mu, &[0.0; 12], &shifted, &[0.0; 12]) - 6.0).abs() < 1e-5);
    }

    #[test]
    fn proximal_policy_weights_rows_by_how_the_behaviour_policy_differed() {
        // Two rows; the actions sit at the pre-update means (unit std).
        let old_mu = vec![0.5f32; 24];
        let actions = old_mu.clone();
        let at_mean = 12.0 * -HALF_LOG_2PI;
        let lp = gaussian_log_prob(&actions, &old_mu, &[0.0; 12]);
        assert!(lp.iter().all(|l| (l - at_mean).abs() < 1e-4), "{lp:?}");
        // Row 0: the behaviour policy gave the action the same probability; row 1: e^-1 of it.
        let behaviour = vec![at_mean, at_mean - 1.0];
        let mut cfg = LearnerConfig::default();
        let (logp, w, off) = proximal(&actions, &behaviour, &old_mu, &[0.0; 12], &cfg);
        assert_eq!(logp, lp);
        assert!((w[0] - 1.0).abs() < 1e-4);
        assert_eq!(w[1], cfg.behaviour_weight_max, "e^1 is capped at {}", cfg.behaviour_weight_max);
        assert!((off - (1.0f32.exp() - 1.0) / 2.0).abs() < 1e-3, "{off}");
        cfg.proximal_policy = ProximalPolicy::Behaviour;
        let (logp, w, _) = proximal(&actions, &behaviour, &old_mu, &[0.0; 12], &cfg);
        assert_eq!((logp, w), (behaviour, vec![1.0, 1.0]));
    }
}
