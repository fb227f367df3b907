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
        let a = mask_tokens(
            &ids,
            &[],
            mask,
            999,
            30522,
            &mut ChaCha8Rng::seed_from_u64(1),
        );
        let b = mask_tokens(
            &ids,
            &[],
            mask,
            999,
            30522,
            &mut ChaCha8Rng::seed_from_u64(1),
        );
        assert_eq!(a, b);
    }
}
