//! Masked language modelling's masking (SPEC §4, BERT's recipe): 15% of the instruction's word
//! tokens are chosen; of those 80% become `[MASK]`, 10% a random token, 10% stay. Special tokens
//! (`[CLS]`, `[SEP]`, padding) are never chosen. Seeded, so a batch is reproducible.
//!
//! What the masked word is predicted from is `model.mlm_context`: the text encoder alone
//! (`text`), or, as the paper's Eq. MLM conditions it, the fused graph `G̃^f` and grid `M̃^f` of the
//! teacher's rollout (`maps`, [`MlmHead::language_to_maps`]; the rollout itself runs in
//! [`super::pretrain`], with the masked instruction so that the maps cannot carry the hidden words).

use candle_core::{Tensor, D};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::model::agent::{Agent, AgentError};
pub use crate::model::heads::MlmHead;

/// One masked instruction: the input ids and, per position, the id to predict (`None` where no
/// prediction is asked).
#[derive(Debug, Clone, PartialEq)]
pub struct Masked {
    pub ids: Vec<u32>,
    pub targets: Vec<Option<u32>>,
}

/// Masks `ids`; `special` are never chosen; random replacements are drawn from
/// `first_word_id..vocab` (BERT's vocabulary keeps its words after the special and unused ids).
pub fn mask_tokens(
    ids: &[u32],
    special: &[u32],
    mask_id: u32,
    first_word_id: u32,
    vocab: u32,
    rng: &mut ChaCha8Rng,
) -> Masked {
    let mut out = Masked {
        ids: ids.to_vec(),
        targets: vec![None; ids.len()],
    };
    for (i, &id) in ids.iter().enumerate() {
        if special.contains(&id) || !rng.gen_bool(0.15) {
            continue;
        }
        out.targets[i] = Some(id);
        let roll: f64 = rng.gen();
        out.ids[i] = if roll < 0.8 {
            mask_id
        } else if roll < 0.9 {
            rng.gen_range(first_word_id..vocab)
        } else {
            id
        };
    }
    out
}

/// An instruction masked for MLM: the masked ids `[1, L]`, its 0/1 mask, and the
/// `(position, id)` pairs to predict.
#[derive(Debug, Clone)]
pub struct MaskedInstruction {
    pub ids: Tensor,
    pub mask: Tensor,
    pub picked: Vec<(usize, u32)>,
}

/// Tokenises and masks `instruction` ([`mask_tokens`]); `None` when nothing was chosen (a very
/// short text).
pub fn mask_instruction(
    agent: &Agent,
    instruction: &str,
    rng: &mut ChaCha8Rng,
) -> Result<Option<MaskedInstruction>, AgentError> {
    let tok = &agent.tokenizer;
    let ids = tok.encode(instruction)?;
    let special: Vec<u32> = ["[CLS]", "[SEP]", "[PAD]", "[UNK]"]
        .iter()
        .filter_map(|t| tok.token_id(t))
        .collect();
    let mask_id = tok.token_id("[MASK]").unwrap_or(103);
    // BERT's vocabulary: ids below 999 are [PAD], [unused…], [UNK], [CLS], [SEP], [MASK]
    let first_word = 999u32.min(tok.vocab_size() as u32 - 1);
    let m = mask_tokens(
        &ids,
        &special,
        mask_id,
        first_word,
        tok.vocab_size() as u32,
        rng,
    );
    let picked: Vec<(usize, u32)> = m
        .targets
        .iter()
        .enumerate()
        .filter_map(|(i, t)| t.map(|t| (i, t)))
        .collect();
    if picked.is_empty() {
        return Ok(None);
    }
    let l = m.ids.len();
    Ok(Some(MaskedInstruction {
        ids: Tensor::from_vec(m.ids, (1, l), &agent.device)?,
        mask: Tensor::ones((1, l), candle_core::DType::F32, &agent.device)?,
        picked,
    }))
}

/// The mean cross-entropy of the MLM head's scores at the masked positions of `hidden: [L, h]`,
/// and how many of them the head's argmax got right.
pub fn masked_word_loss(
    agent: &Agent,
    hidden: &Tensor,
    picked: &[(usize, u32)],
) -> candle_core::Result<(Tensor, usize)> {
    let dev = &agent.device;
    let rows = Tensor::from_vec(
        picked.iter().map(|p| p.0 as u32).collect::<Vec<u32>>(),
        picked.len(),
        dev,
    )?;
    let scores = agent.mlm.forward(
        &hidden.index_select(&rows, 0)?,
        agent.text.word_embeddings(),
    )?;
    let logp = crate::model::nn::log_softmax(&scores, D::Minus1)?;
    let targets = Tensor::from_vec(
        picked.iter().map(|p| p.1).collect::<Vec<u32>>(),
        (picked.len(), 1),
        dev,
    )?;
    let best: Vec<u32> = logp.argmax(D::Minus1)?.to_vec1()?;
    let correct = best.iter().zip(picked).filter(|(b, p)| **b == p.1).count();
    Ok((logp.gather(&targets, 1)?.mean_all()?.neg()?, correct))
}

/// The MLM loss of one instruction with `model.mlm_context = "text"`: mask it, encode it with
/// the text encoder alone, and take [`masked_word_loss`]; also the fraction of masked words
/// predicted right. `None` when nothing was chosen.
pub fn mlm_loss(
    agent: &Agent,
    instruction: &str,
    rng: &mut ChaCha8Rng,
) -> Result<Option<(Tensor, f64)>, AgentError> {
    let Some(m) = mask_instruction(agent, instruction, rng)? else {
        return Ok(None);
    };
    let hidden = agent.text.forward(&m.ids, None, &m.mask)?.squeeze(0)?;
    let (loss, correct) = masked_word_loss(agent, &hidden, &m.picked)?;
    Ok(Some((loss, correct as f64 / m.picked.len() as f64)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn fifteen_percent_with_the_80_10_10_split() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (cls, sep, pad, mask) = (101u32, 102u32, 0u32, 103u32);
        let (mut chosen, mut masked, mut random, mut kept, mut words) =
            (0usize, 0usize, 0usize, 0usize, 0usize);
        for n in 0..4000u32 {
            let mut ids = vec![cls];
            ids.extend((0..20).map(|k| 2000 + (n * 31 + k * 7) % 5000));
            ids.push(sep);
            ids.extend([pad; 4]);
            let m = mask_tokens(&ids, &[cls, sep, pad], mask, 999, 30522, &mut rng);
            words += 20;
            for (i, t) in m.targets.iter().enumerate() {
                let Some(t) = t else {
                    assert_eq!(m.ids[i], ids[i], "unchosen tokens are untouched");
                    continue;
                };
                assert!(
                    ![cls, sep, pad].contains(&ids[i]),
                    "special tokens are never chosen"
                );
                assert_eq!(*t, ids[i]);
                chosen += 1;
                if m.ids[i] == mask {
                    masked += 1;
                } else if m.ids[i] == ids[i] {
                    kept += 1;
                } else {
                    random += 1;
                }
            }
        }
        let frac = chosen as f64 / words as f64;
        assert!((frac - 0.15).abs() < 0.01, "{frac}");
        let c = chosen as f64;
        assert!((masked as f64 / c - 0.8).abs() < 0.02);
        // a random replacement can hit the same id (rare): random + kept ≈ 20 %
        assert!((random as f64 / c - 0.1).abs() < 0.02 && (kept as f64 / c - 0.1).abs() < 0.02);
        // reproducible
        let ids: Vec<u32> = (2000..2030).collect();
        let draw = || {
            mask_tokens(
                &ids,
                &[],
                mask,
                999,
                30522,
                &mut ChaCha8Rng::seed_from_u64(1),
            )
        };
        assert_eq!(draw(), draw());
    }
}
