//! Feature dropout on the observations a training pass sees (DUET's and ETPNav's `feat_dropout`,
//! 0.4 in their fine-tuning): each value of the RGB features, global and patch, is zeroed with
//! probability `p` and the rest scaled by 1/(1−p). It regularises the policy against the look of
//! the few training houses. The masks come from the run's seeded RNG (candle's own dropout draws
//! from an RNG that cannot be seeded), so a run stays reproducible and resumable bit for bit.
//! Depth features are left alone: the waypoint predictor and the grid map's geometry read them.

use candle_core::{Result, Tensor};
use rand::Rng;

use crate::model::booster::Observation;

/// `obs` with dropout `p` on its RGB features; `obs` itself when `p` is 0.
pub fn feature_dropout(obs: &Observation, p: f64, rng: &mut impl Rng) -> Result<Observation> {
    if p <= 0.0 {
        return Ok(obs.clone());
    }
    if p >= 1.0 {
        candle_core::bail!("feat_dropout = {p} must be below 1");
    }
    let scale = (1.0 / (1.0 - p)) as f32;
    let mut draw = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| if rng.gen_bool(p) { 0.0 } else { scale })
            .collect()
    };
    let mut out = obs.clone();
    let mask = draw(obs.rgb_global.elem_count());
    out.rgb_global = obs.rgb_global.mul(&Tensor::from_vec(
        mask,
        obs.rgb_global.shape(),
        obs.rgb_global.device(),
    )?)?;
    let mask = draw(obs.rgb_patches.len());
    for (v, m) in out.rgb_patches.iter_mut().zip(mask) {
        *v *= m;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use stbooster_simbridge::Pose;

    fn obs() -> Observation {
        let dev = Device::Cpu;
        Observation {
            pose: Pose {
                position: [0.0; 3],
                heading: 0.0,
            },
            rgb_global: Tensor::ones((12, 100), candle_core::DType::F32, &dev).unwrap(),
            rgb_patches: vec![2.0; 12 * 4 * 4 * 8],
            patch_grid: 4,
            depth: Tensor::ones((12, 8), candle_core::DType::F32, &dev).unwrap(),
            pooled_depth: vec![1.0; 12 * 16],
        }
    }

    #[test]
    fn feature_dropout_zeroes_p_of_the_rgb_values_scales_the_rest_and_repeats_with_the_seed() {
        let o = obs();
        let a = feature_dropout(&o, 0.4, &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        let g: Vec<f32> = a.rgb_global.flatten_all().unwrap().to_vec1().unwrap();
        let zeros = g.iter().filter(|v| **v == 0.0).count() as f64 / g.len() as f64;
        assert!((zeros - 0.4).abs() < 0.05, "{zeros}");
        assert!(g.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.6).abs() < 1e-6));
        let pz = a.rgb_patches.iter().filter(|v| **v == 0.0).count() as f64 / 1536.0;
        assert!((pz - 0.4).abs() < 0.05, "{pz}");
        assert!(a
            .rgb_patches
            .iter()
            .all(|v| *v == 0.0 || (*v - 2.0 / 0.6).abs() < 1e-5));
        // depth untouched; the same seed gives the same masks; p = 0 is the identity
        assert_eq!(a.pooled_depth, o.pooled_depth);
        let b = feature_dropout(&o, 0.4, &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        assert_eq!(a.rgb_patches, b.rgb_patches);
        let id = feature_dropout(&o, 0.0, &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        assert_eq!(id.rgb_patches, o.rgb_patches);
        assert!(feature_dropout(&o, 1.0, &mut ChaCha8Rng::seed_from_u64(7)).is_err());
    }
}
