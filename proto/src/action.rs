//! The action distribution actors and learner agree on: a diagonal Gaussian over the 12
//! joint actions (means from the policy, one learned log-std per joint). The actors record
//! behaviour log-probs with [`gaussian_log_prob`]; the learner's PPO ratio must use the
//! same density, so it lives here, once.

/// ln(2π) / 2.
pub const HALF_LOG_2PI: f32 = 0.918_938_5;

/// log N(a; mean, exp(log_std)²), summed over the joints.
pub fn gaussian_log_prob(a: &[f32], mean: &[f32], log_std: &[f32]) -> f32 {
    a.iter()
        .zip(mean)
        .zip(log_std)
        .map(|((a, m), ls)| {
            let z = (a - m) / ls.exp();
            -0.5 * z * z - ls - HALF_LOG_2PI
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_prob_of_the_mean_and_one_std_off() {
        let lp = gaussian_log_prob(&[0.0; 12], &[0.0; 12], &[0.0; 12]);
        assert!((lp - 12.0 * -HALF_LOG_2PI).abs() < 1e-4);
        let lp2 = gaussian_log_prob(&[1.0; 12], &[0.0; 12], &[0.0; 12]);
        assert!((lp2 - (lp - 6.0)).abs() < 1e-4);
        // A wider Gaussian: log σ per joint comes off.
        let lp3 = gaussian_log_prob(&[0.0; 12], &[0.0; 12], &[1.0; 12]);
        assert!((lp3 - (lp - 12.0)).abs() < 1e-4);
    }
}
