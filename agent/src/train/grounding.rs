//! The grounding probe (`stbooster probe-instruction`): how much a checkpoint's policy reads the
//! instruction, measured on teacher-forced rollouts of any split (val_unseen by default) without
//! the noise of closed-loop success. Each rollout is decided under its own instruction and
//! under another path's in the same house (as instruction contrast pairs them,
//! [`super::pretrain::contrast_partners`], the partner drawn by a seeded RNG), on the same maps,
//! without feature dropout. Reported: the log-likelihood ratio of the teacher's actions under the
//! two, `log P(path | I) − log P(path | I')` (0 for a policy that ignores the words), the
//! fraction of rollouts where it is positive (the instruction told apart from another path's),
//! and the fused argmax's agreement with the teacher under each instruction.
//!
//! With [`ProbeOther::Directions`], [`ProbeOther::Rooms`] or [`ProbeOther::Objects`] the other
//! instruction is the rollout's own with one class of words changed
//! ([`stbooster_scenes::instructions::perturb`]: `left` ↔ `right`, the room names, the furniture
//! names and colours), which tells the cues apart: a ratio near 0 under one of them says the
//! policy does not read that class.

use serde::Serialize;

use super::config::TrainConfig;
use super::pretrain::{contrast_loss, contrast_partners, encode_text};
use super::rollout::{FeatureCache, Rollout};
use super::state::{Result, TrainError};
use crate::eval::report::{mean_ci95, Z_95};
use crate::model::agent::Agent;
use stbooster_scenes::instructions::{perturb, Perturbation};

/// What each rollout's own instruction is compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProbeOther {
    /// Another path's instruction in the same house.
    #[default]
    Path,
    /// The own instruction with `left` and `right` swapped.
    Directions,
    /// The own instruction with every room name changed to another room kind's.
    Rooms,
    /// The own instruction with every furniture name and colour changed.
    Objects,
}

impl ProbeOther {
    fn perturbation(self) -> Option<Perturbation> {
        match self {
            ProbeOther::Path => None,
            ProbeOther::Directions => Some(Perturbation::Directions),
            ProbeOther::Rooms => Some(Perturbation::Rooms),
            ProbeOther::Objects => Some(Perturbation::Objects),
        }
    }
}

/// One rollout's probe.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeEpisode {
    pub episode_id: String,
    /// The episode whose instruction was the other one (its own, perturbed, under a perturbation).
    pub other: String,
    pub decisions: usize,
    pub ratio: f64,
    pub agree_own: usize,
    pub agree_other: usize,
}

/// The probe over a split.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    pub split: String,
    /// What the own instruction was compared with.
    pub other: ProbeOther,
    /// Rollouts compared.
    pub episodes: usize,
    /// Rollouts left out: no other path in their house, or (a perturbation) no word of its class.
    pub skipped: usize,
    /// Mean log-likelihood ratio (nats) with its 95% interval over episodes (normal).
    pub mean_ratio: f64,
    pub mean_ratio_ci: [f64; 2],
    /// Fraction of episodes with a positive ratio, with its Wilson 95% interval.
    pub told_apart: f64,
    pub told_apart_ci: [f64; 2],
    /// Teacher agreement of the fused argmax over all decisions, own and other instruction.
    pub agreement_own: f64,
    pub agreement_other: f64,
    pub per_episode: Vec<ProbeEpisode>,
}

/// Wilson score interval at 95%.
pub fn wilson(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n_f, p) = (Z_95, n as f64, k as f64 / n as f64);
    let d = 1.0 + z * z / n_f;
    let c = (p + z * z / (2.0 * n_f)) / d;
    let h = z * (p * (1.0 - p) / n_f + z * z / (4.0 * n_f * n_f)).sqrt() / d;
    [(c - h).max(0.0), (c + h).min(1.0)]
}

/// Runs the probe on `rollouts` (all of one split); `progress(i)` after each.
pub fn probe(
    agent: &Agent,
    cache: &FeatureCache,
    rollouts: &[Rollout],
    split: &str,
    other_kind: ProbeOther,
    seed: u64,
    mut progress: impl FnMut(usize),
) -> Result<ProbeReport> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // no feature dropout: the policy as it evaluates; the other training values are unused
    let tcfg = TrainConfig {
        feat_dropout: 0.0,
        ..Default::default()
    };
    let partners = contrast_partners(rollouts);
    let mut per_episode = vec![];
    for (i, r) in rollouts.iter().enumerate() {
        progress(i + 1);
        let (other_id, other_text) = match other_kind.perturbation() {
            None => {
                let p = &partners[i];
                if p.is_empty() {
                    continue;
                }
                let o = &rollouts[p[rng.gen_range(0..p.len())]];
                (o.episode_id.clone(), o.instruction.clone())
            }
            Some(pert) => {
                let t = perturb(&r.instruction, pert);
                if t == r.instruction {
                    continue;
                }
                (r.episode_id.clone(), t)
            }
        };
        let own_t = encode_text(agent, &r.instruction, false)?;
        let other_t = encode_text(agent, &other_text, false)?;
        let c = contrast_loss(agent, cache, r, &own_t, &other_t, &tcfg, &mut rng)?;
        if c.loss.is_some() {
            per_episode.push(ProbeEpisode {
                episode_id: r.episode_id.clone(),
                other: other_id,
                decisions: c.decisions,
                ratio: c.ratio,
                agree_own: c.correct,
                agree_other: c.correct_other,
            });
        }
    }
    let n = per_episode.len();
    let ratios: Vec<f64> = per_episode.iter().map(|e| e.ratio).collect();
    let Some((mean, lo, hi)) = mean_ci95(&ratios) else {
        return Err(TrainError::Invalid(format!(
            "probe on {split}: {n} of {} rollouts could be compared ({}; 2 are needed)",
            rollouts.len(),
            match other_kind {
                ProbeOther::Path => "with another path's instruction in the same house",
                _ => "with a perturbation that changes a word of their instruction",
            }
        )));
    };
    let nf = n as f64;
    let told = per_episode.iter().filter(|e| e.ratio > 0.0).count();
    let decisions: usize = per_episode
        .iter()
        .map(|e| e.decisions)
        .sum::<usize>()
        .max(1);
    let agree = |f: fn(&ProbeEpisode) -> usize| {
        per_episode.iter().map(f).sum::<usize>() as f64 / decisions as f64
    };
    Ok(ProbeReport {
        split: split.to_string(),
        other: other_kind,
        episodes: n,
        skipped: rollouts.len() - n,
        mean_ratio: mean,
        mean_ratio_ci: [lo, hi],
        told_apart: told as f64 / nf,
        told_apart_ci: wilson(told, n),
        agreement_own: agree(|e| e.agree_own),
        agreement_other: agree(|e| e.agree_other),
        per_episode,
    })
}

#[cfg(test)]
mod tests {
    use super::wilson;

    #[test]
    fn wilson_interval_matches_the_formula() {
        // 43 of 129: the shipped SR, [25.8, 41.8] in docs/RESULTS.md
        let [lo, hi] = wilson(43, 129);
        assert!(
            (lo - 0.258).abs() < 5e-4 && (hi - 0.418).abs() < 5e-4,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0), [0.0, 1.0]);
    }
}
