//! Cell2Node (paper §MGAF, SPEC §3 step 1): grid features into the topological domain. The
//! current visited node takes `n' = mean` over the non-empty cells of `M_t` (and keeps that for
//! later steps); each ghost takes the cell under its projected position, or zeros plus a learned
//! "not on grid" vector when it falls outside the map; earlier visited nodes reuse what they were
//! given at their own step; the stop node gets zeros.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

/// Where a node's `G'` feature comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum CellSource {
    /// The stop node.
    Stop,
    /// The visited node the agent stands on: the mean of the non-empty cells.
    CurrentVisited,
    /// An earlier visited node: the `n'` it was given then (`[h]`).
    Stored(Vec<f32>),
    /// A ghost on grid cell `index` (`r·U + c`), or off the grid.
    Ghost(Option<usize>),
}

#[derive(Debug, Clone)]
pub struct Cell2Node {
    not_on_grid: Tensor,
}

impl Cell2Node {
    pub fn new(vb: VarBuilder, hidden: usize) -> Result<Self> {
        Ok(Cell2Node {
            not_on_grid: vb.get_with_hints(
                hidden,
                "not_on_grid",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
        })
    }

    /// `cells: [U·V, h]`, `nonempty: [U·V]` → `G': [N, h]` in the order of `sources`, and the
    /// current visited node's `n'` (`[h]`) when it is among them.
    pub fn forward(
        &self,
        cells: &Tensor,
        nonempty: &[bool],
        sources: &[CellSource],
    ) -> Result<(Tensor, Option<Tensor>)> {
        let (n_cells, h) = cells.dims2()?;
        if n_cells != nonempty.len() {
            candle_core::bail!(
                "cell2node: {n_cells} cells but {} nonempty flags",
                nonempty.len()
            );
        }
        let dev = cells.device();
        let idx: Vec<u32> = (0..n_cells as u32)
            .filter(|&i| nonempty[i as usize])
            .collect();
        let mean = if idx.is_empty() {
            Tensor::zeros(h, cells.dtype(), dev)?
        } else {
            let n = idx.len();
            cells
                .index_select(&Tensor::from_vec(idx, n, dev)?, 0)?
                .mean(0)?
        };
        let mut rows = Vec::with_capacity(sources.len());
        let mut current = None;
        for s in sources {
            let row = match s {
                CellSource::Stop => Tensor::zeros(h, cells.dtype(), dev)?,
                CellSource::CurrentVisited => {
                    current = Some(mean.clone());
                    mean.clone()
                }
                CellSource::Stored(v) => Tensor::from_slice(v, h, dev)?,
                CellSource::Ghost(Some(i)) => cells.get(*i)?,
                CellSource::Ghost(None) => self.not_on_grid.clone(),
            };
            rows.push(row);
        }
        Ok((Tensor::stack(&rows, 0)?, current))
    }
}

/// Mean over the last-but-one axis of the rows flagged in `mask` (helper for tests and callers).
pub fn masked_mean(x: &Tensor, mask: &[bool]) -> Result<Tensor> {
    let m: Vec<f32> = mask.iter().map(|&b| b as u8 as f32).collect();
    let n = m.iter().sum::<f32>().max(1.0);
    let mt = Tensor::from_vec(m, (mask.len(), 1), x.device())?;
    x.broadcast_mul(&mt)?.sum(D::Minus2)? / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn sources_map_to_the_right_features() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let c2n = Cell2Node::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), 2).unwrap();
        // 4 cells, cells 1 and 2 non-empty
        let cells = Tensor::from_vec(vec![0f32, 0., 1., 3., 5., 7., 0., 0.], (4, 2), &dev).unwrap();
        let nonempty = [false, true, true, false];
        let srcs = [
            CellSource::Stop,
            CellSource::CurrentVisited,
            CellSource::Stored(vec![9.0, 8.0]),
            CellSource::Ghost(Some(2)),
            CellSource::Ghost(None),
        ];
        let (g, cur) = c2n.forward(&cells, &nonempty, &srcs).unwrap();
        let g: Vec<Vec<f32>> = g.to_vec2().unwrap();
        assert_eq!(g[0], vec![0.0, 0.0]);
        assert_eq!(g[1], vec![3.0, 5.0]);
        assert_eq!(cur.unwrap().to_vec1::<f32>().unwrap(), vec![3.0, 5.0]);
        assert_eq!(g[2], vec![9.0, 8.0]);
        assert_eq!(g[3], vec![5.0, 7.0]);
        assert_eq!(g[4], c2n.not_on_grid.to_vec1::<f32>().unwrap());
        let mm = masked_mean(&cells, &nonempty)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(mm, vec![3.0, 5.0]);
    }

    /// Regression (issue 19): a `nonempty` of the wrong length was an `assert!`.
    #[test]
    fn cells_and_flags_of_different_lengths_are_an_error() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let c2n = Cell2Node::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), 2).unwrap();
        let cells = Tensor::zeros((4, 2), DType::F32, &dev).unwrap();
        let e = c2n
            .forward(&cells, &[true; 3], &[CellSource::Stop])
            .unwrap_err()
            .to_string();
        assert!(e.contains("4 cells but 3 nonempty flags"), "{e}");
    }
}
