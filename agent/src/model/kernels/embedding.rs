//! An embedding lookup whose backward writes the table's gradient once (issue 17).
//!
//! candle's `Embedding` is `index_select`, and its backward puts a zero tensor of the table's
//! size into the gradient store, then `index_add` copies that tensor whole before it adds the
//! rows: for the text encoder's 30 522 × 384 word table, a 47 MB memset and a 47 MB copy a step.
//! Here the backward fills one zero table and adds the rows into it, in the order candle adds
//! them (so the same bits), and hands it to the side store of [`super::backward`], which keeps
//! it as it is.

use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Module, Result, Shape, Tensor};

use super::{f32_data, to_side};

/// `table[ids]`: `table: [v, h]`, `ids: u32 [..]` → `[.., h]`, with the table's gradient.
/// candle's `Embedding::forward` on other dtypes and devices.
pub fn embedding(table: &Tensor, ids: &Tensor) -> Result<Tensor> {
    let (_, h) = table.dims2()?;
    let fast = table.dtype() == DType::F32
        && ids.dtype() == DType::U32
        && matches!(table.device(), Device::Cpu)
        && matches!(ids.device(), Device::Cpu);
    if !fast {
        return candle_nn::Embedding::new(table.clone(), h).forward(ids);
    }
    let mut dims = ids.dims().to_vec();
    dims.push(h);
    table
        .contiguous()?
        .apply_op2(&ids.contiguous()?, Lookup)?
        .reshape(dims)
}

/// The ids as indices of a table of `rows`, each checked.
fn indices<'a>(s: &'a CpuStorage, l: &Layout, rows: usize) -> Result<&'a [u32]> {
    let CpuStorage::U32(v) = s else {
        candle_core::bail!(
            "embedding: u32 ids only, got {:?}",
            candle_core::backend::BackendStorage::dtype(s)
        )
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("embedding: the ids must be contiguous")
    };
    let ids = &v[a..b];
    if let Some(bad) = ids.iter().find(|&&i| i as usize >= rows) {
        candle_core::bail!("embedding: id {bad} outside a table of {rows} rows")
    }
    Ok(ids)
}

struct Lookup;

impl CustomOp2 for Lookup {
    fn name(&self) -> &'static str {
        "embedding"
    }

    fn cpu_fwd(
        &self,
        st: &CpuStorage,
        lt: &Layout,
        si: &CpuStorage,
        li: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let table = f32_data(st, lt, self.name())?;
        let (rows, h) = lt.shape().dims2()?;
        let ids = indices(si, li, rows)?;
        let mut out = Vec::with_capacity(ids.len() * h);
        for &i in ids {
            out.extend_from_slice(&table[i as usize * h..][..h]);
        }
        Ok((CpuStorage::F32(out), Shape::from((ids.len(), h))))
    }

    fn bwd(
        &self,
        table: &Tensor,
        ids: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows, h) = table.dims2()?;
        let back = Scatter { rows, h };
        let dt = ids.apply_op2_no_bwd(&grad.contiguous()?, &back)?;
        Ok((to_side(table, dt)?, None))
    }
}

/// [`Lookup`]'s backward: `(ids, dy)` → `[rows, h]`, zero but for the rows the ids name, which
/// sum their `dy` rows in the ids' order (candle's `index_add` over a zero table).
struct Scatter {
    rows: usize,
    h: usize,
}

impl CustomOp2 for Scatter {
    fn name(&self) -> &'static str {
        "embedding-scatter"
    }

    fn cpu_fwd(
        &self,
        si: &CpuStorage,
        li: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (rows, h) = (self.rows, self.h);
        let ids = indices(si, li, rows)?;
        let g = f32_data(sg, lg, self.name())?;
        if g.len() != ids.len() * h {
            candle_core::bail!(
                "{}: a gradient of {} values for {} ids of {h}",
                self.name(),
                g.len(),
                ids.len()
            );
        }
        let mut dt = vec![0f32; rows * h];
        for (&i, row) in ids.iter().zip(g.chunks_exact(h.max(1))) {
            for (d, &v) in dt[i as usize * h..][..h].iter_mut().zip(row) {
                *d += v;
            }
        }
        Ok((CpuStorage::F32(dt), Shape::from((rows, h))))
    }
}

#[cfg(test)]
mod tests {
    use super::super::max_abs_diff;
    use super::*;
    use candle_core::Var;

    #[test]
    fn equals_candles_embedding_in_value_and_gradient() {
        let dev = Device::Cpu;
        let table = Var::from_tensor(&Tensor::randn(0f32, 1.0, (9, 4), &dev).unwrap()).unwrap();
        // repeated ids (their rows summed) and an id never used (its row zero)
        let ids = Tensor::new(&[[3u32, 1, 3], [0, 8, 3]], &dev).unwrap();
        let theirs_e = candle_nn::Embedding::new(table.as_tensor().clone(), 4);
        let ours = embedding(&table, &ids).unwrap();
        let theirs = theirs_e.forward(&ids).unwrap();
        assert_eq!(ours.dims(), &[2, 3, 4]);
        assert_eq!(max_abs_diff(&ours, &theirs), 0.0);
        let mix = Tensor::randn(0f32, 1.0, (2, 3, 4), &dev).unwrap();
        let go = super::super::backward(&(&ours * &mix).unwrap().sum_all().unwrap()).unwrap();
        let gt = (&theirs * &mix)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let (a, b) = (go.get(&table).unwrap(), gt.get(&table).unwrap());
        assert_eq!(max_abs_diff(a, b), 0.0);
        // and without the side store
        let gp = (&ours * &mix)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_eq!(max_abs_diff(gp.get(&table).unwrap(), b), 0.0);
    }

    #[test]
    fn an_id_outside_the_table_is_an_error() {
        let dev = Device::Cpu;
        let table = Tensor::zeros((5, 2), DType::F32, &dev).unwrap();
        let ids = Tensor::new(&[1u32, 5], &dev).unwrap();
        let err = embedding(&table, &ids).unwrap_err().to_string();
        assert!(err.contains("id 5 outside a table of 5 rows"), "{err}");
    }
}
