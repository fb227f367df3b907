//! Feature dropout on the observations a training pass sees (DUET's and ETPNav's `feat_dropout`,
//! 0.4 in their fine-tuning): each value of the RGB features, global and patch, is zeroed with
//! probability `p` and the rest scaled by 1/(1−p). It regularises the policy against the look of
//! the few training houses. The masks come from the run's seeded RNG (candle's own dropout draws
//! from an RNG that cannot be seeded), so a run stays reproducible and resumable bit for bit.
//! Depth features are left alone: the waypoint predictor and the grid map's geometry read them.
//!
//! [`EnvDrop`] is the environmental dropout of EnvDrop (Tan et al., 2019; `train.env_dropout`):
//! one mask over the RGB feature *channels*, drawn once per episode and applied to every view of
//! every panorama of it, so that the episode's house is seen with the same features missing
//! everywhere, as a house with another look would be; a policy cannot then recognise a training
//! house by a few channels of its appearance.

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

/// One episode's environmental dropout: the channel masks are drawn from `rng` at the first
/// observation (when the feature sizes are known) and kept for the rest of the episode.
#[derive(Debug, Clone)]
pub struct EnvDrop {
    p: f64,
    /// (global channels, patch channels), each 0 or 1/(1−p)
    mask: Option<(Vec<f32>, Vec<f32>)>,
}

impl EnvDrop {
    /// A new episode's dropout with probability `p` per channel (0: off, draws nothing).
    pub fn new(p: f64) -> Result<EnvDrop> {
        if !(0.0..1.0).contains(&p) {
            candle_core::bail!("env_dropout = {p} must be in [0, 1)");
        }
        Ok(EnvDrop { p, mask: None })
    }

    /// `obs` with the episode's channels dropped; `obs` itself when `p` is 0.
    pub fn apply(&mut self, obs: Observation, rng: &mut impl Rng) -> Result<Observation> {
        if self.p <= 0.0 {
            return Ok(obs);
        }
        let (views, gdim) = obs.rgb_global.dims2()?;
        let cells = views * obs.patch_grid * obs.patch_grid;
        if cells == 0 || !obs.rgb_patches.len().is_multiple_of(cells) {
            candle_core::bail!(
                "env_dropout: {} patch values do not split into {views} views of {g}×{g} cells",
                obs.rgb_patches.len(),
                g = obs.patch_grid
            );
        }
        let pdim = obs.rgb_patches.len() / cells;
        let (p, scale) = (self.p, (1.0 / (1.0 - self.p)) as f32);
        let (g, pm) = self.mask.get_or_insert_with(|| {
            let mut draw = |n: usize| -> Vec<f32> {
                (0..n)
                    .map(|_| if rng.gen_bool(p) { 0.0 } else { scale })
                    .collect()
            };
            let g = draw(gdim);
            (g, draw(pdim))
        });
        if g.len() != gdim || pm.len() != pdim {
            candle_core::bail!(
                "env_dropout: the episode's features changed size ({}/{} channels, now {gdim}/{pdim})",
                g.len(),
                pm.len()
            );
        }
        let mut out = obs;
        let m = Tensor::from_slice(g, (1, gdim), out.rgb_global.device())?;
        out.rgb_global = out.rgb_global.broadcast_mul(&m)?;
        for (v, m) in out.rgb_patches.iter_mut().zip(pm.iter().cycle()) {
            *v *= m;
        }
        Ok(out)
    }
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
            rooms: None,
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

    #[test]
    fn env_dropout_drops_the_same_channels_in_every_view_and_panorama_of_an_episode() {
        let o = obs();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut e = EnvDrop::new(0.5).unwrap();
        let a = e.apply(o.clone(), &mut rng).unwrap();
        let b = e.apply(o.clone(), &mut rng).unwrap();
        // the second panorama of the episode: the same mask
        assert_eq!(a.rgb_patches, b.rgb_patches);
        let g: Vec<Vec<f32>> = a.rgb_global.to_vec2().unwrap();
        assert!(
            g.iter().all(|view| view == &g[0]),
            "one mask for all 12 views"
        );
        let dropped = g[0].iter().filter(|v| **v == 0.0).count();
        assert!((30..=70).contains(&dropped), "{dropped} of 100 channels");
        assert!(g[0].iter().all(|v| *v == 0.0 || (*v - 2.0).abs() < 1e-6));
        // patches: channel c of every view and cell shares its fate
        let pdim = 8;
        for (i, v) in a.rgb_patches.iter().enumerate() {
            assert_eq!(*v, a.rgb_patches[i % pdim], "value {i}");
        }
        // a new episode draws a new mask; the same seed repeats; p = 0 draws nothing
        let c = EnvDrop::new(0.5)
            .unwrap()
            .apply(o.clone(), &mut rng)
            .unwrap();
        assert_ne!(c.rgb_global.to_vec2::<f32>().unwrap(), g);
        let mut r2 = ChaCha8Rng::seed_from_u64(3);
        let a2 = EnvDrop::new(0.5)
            .unwrap()
            .apply(o.clone(), &mut r2)
            .unwrap();
        assert_eq!(a2.rgb_patches, a.rgb_patches);
        let mut r3 = ChaCha8Rng::seed_from_u64(3);
        let id = EnvDrop::new(0.0)
            .unwrap()
            .apply(o.clone(), &mut r3)
            .unwrap();
        assert_eq!(id.rgb_patches, o.rgb_patches);
        assert_eq!(r3.gen::<u64>(), ChaCha8Rng::seed_from_u64(3).gen::<u64>());
        assert!(EnvDrop::new(1.0).is_err());
    }
}
