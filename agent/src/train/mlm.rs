//! Masked language modelling's masking (SPEC §4, BERT's recipe): 15% of the instruction's word
//! tokens are chosen; of those 80% become `[MASK]`, 10% a random token, 10% stay. Special tokens
//! (`[CLS]`, `[SEP]`, padding) are never chosen. Seeded, so a batch is reproducible.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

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

/// BERT's MLM head: dense + GELU + LayerNorm, then scores against the word embeddings (tied) plus
/// a per-word bias.
#[derive(Debug, Clone)]
pub struct MlmHead {
    dense: candle_nn::Linear,
    ln: crate::model::nn::LayerNorm,
    bias: candle_core::Tensor,
}

impl MlmHead {
    pub fn new(
        vb: candle_nn::VarBuilder,
        cfg: &crate::model::encoders::text::BertConfig,
    ) -> candle_core::Result<Self> {
        let h = cfg.hidden_size;
        Ok(MlmHead {
            dense: candle_nn::linear(h, h, vb.pp("dense"))?,
            ln: crate::model::nn::LayerNorm::new(vb.pp("ln"), h, cfg.layer_norm_eps)?,
            bias: vb.get_with_hints(cfg.vocab_size, "bias", candle_nn::Init::Const(0.0))?,
        })
    }

    /// `hidden: [n, h]` → word scores `[n, vocab]`.
    pub fn forward(
        &self,
        hidden: &candle_core::Tensor,
        words: &candle_core::Tensor,
    ) -> candle_core::Result<candle_core::Tensor> {
        use candle_core::Module;
        let x = self.ln.forward(&self.dense.forward(hidden)?.gelu_erf()?)?;
        x.matmul(&words.t()?)?.broadcast_add(&self.bias)
    }
}

/// The MLM loss of one instruction: mask it ([`mask_tokens`]), encode, and take the mean
/// cross-entropy at the chosen positions. `None` when nothing was chosen (a very short text).
pub fn mlm_loss(
    agent: &crate::model::agent::Agent,
    instruction: &str,
    rng: &mut ChaCha8Rng,
) -> std::result::Result<Option<candle_core::Tensor>, crate::model::agent::AgentError> {
    use candle_core::{Tensor, D};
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
    let dev = &agent.device;
    let l = m.ids.len();
    let input = Tensor::from_vec(m.ids.clone(), (1, l), dev)?;
    let mask = Tensor::ones((1, l), candle_core::DType::F32, dev)?;
    let hidden = agent.text.forward(&input, None, &mask)?.squeeze(0)?;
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
    Ok(Some(logp.gather(&targets, 1)?.mean_all()?.neg()?))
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
