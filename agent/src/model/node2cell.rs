//! Node2Cell's geometry (SPEC §3, MGAF step 5): which visited nodes project onto the local grid
//! and to which cell, and the distance discount `D_i` that spreads node `i`'s feature over the
//! cells. The learned part (`MF = Linear(2h → h) + LN` over `[Σ_i D_i ⊙ ñ_i ; M̃]`) lives with the
//! other MGAF layers.
//!
//! `D_i[n] = (d_max − d_i,n) / (d_max − d_min)`, where `d_i,n` is the Euclidean distance in cells
//! from cell `n` to node `i`'s cell and the min / max run over the cells `n` for that node (the
//! paper's text is ambiguous; this is SPEC's reading). So `D_i` is 1 on the node's own cell and 0
//! on the farthest cell.

use stbooster_sim::Pose;

use super::frame::world_to_ego;
use super::grid_map::GridConfig;

/// Visited nodes within this distance of the agent project onto the grid (U_b), metres.
pub const NODE_RANGE_M: f64 = 5.5;

/// The discount of every node over every cell: `[nodes][rows · cols]`, cells row-major.
/// A grid of one cell (where `d_max = d_min`) gives 1.
pub fn discount_matrix(node_cells: &[(usize, usize)], rows: usize, cols: usize) -> Vec<Vec<f32>> {
    node_cells
        .iter()
        .map(|&(ri, ci)| {
            let d: Vec<f64> = (0..rows)
                .flat_map(|r| (0..cols).map(move |c| (r, c)))
                .map(|(r, c)| (r as f64 - ri as f64).hypot(c as f64 - ci as f64))
                .collect();
            let lo = d.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = d.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            d.iter()
                .map(|&x| {
                    if hi > lo {
                        ((hi - x) / (hi - lo)) as f32
                    } else {
                        1.0
                    }
                })
                .collect()
        })
        .collect()
}

/// The nodes (indices into `nodes`, habitat positions) whose floor distance from the agent at
/// `pose` is at most `radius_m`, each with the grid cell it projects onto. A node exactly on the
/// grid's outer edge (possible only when `radius_m` reaches it) is clamped onto the border cell.
pub fn nodes_in_range(
    nodes: &[[f64; 3]],
    pose: &Pose,
    grid: &GridConfig,
    radius_m: f64,
) -> Vec<(usize, (usize, usize))> {
    nodes
        .iter()
        .enumerate()
        .filter_map(|(i, &q)| {
            let (fwd, left) = world_to_ego(pose.position, pose.heading, q);
            (fwd.hypot(left) <= radius_m).then(|| (i, grid.cell_of_ego_clamped(fwd, left)))
        })
        .collect()
}

/// Node2Cell's weights `[cells][n_tokens]` row-major (`MgafInputs::node_to_cell`): column `t` is
/// `D_i` for a visited node (token `t`, habitat position) within [`NODE_RANGE_M`] of the agent at
/// `pose`, zeros for every other token.
pub fn node_to_cell_weights(
    visited: &[(usize, [f64; 3])],
    n_tokens: usize,
    pose: &Pose,
    grid: &GridConfig,
) -> Vec<f32> {
    let positions: Vec<[f64; 3]> = visited.iter().map(|v| v.1).collect();
    let in_range = nodes_in_range(&positions, pose, grid, NODE_RANGE_M);
    let disc = discount_matrix(
        &in_range.iter().map(|x| x.1).collect::<Vec<_>>(),
        grid.rows,
        grid.cols,
    );
    let mut w = vec![0f32; grid.num_cells() * n_tokens];
    for ((i, _), d) in in_range.iter().zip(&disc) {
        let t = visited[*i].0;
        for (cell, v) in d.iter().enumerate() {
            w[cell * n_tokens + t] = *v;
        }
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discount_on_a_3x3_grid_by_hand() {
        let m = discount_matrix(&[(0, 0), (1, 1), (2, 1)], 3, 3);
        let (r2, r5, r8) = (2f64.sqrt(), 5f64.sqrt(), 8f64.sqrt());
        // node at the corner (0, 0): distances 0 1 2 / 1 √2 √5 / 2 √5 √8, d_max = √8
        let corner: Vec<f32> = [0.0, 1.0, 2.0, 1.0, r2, r5, 2.0, r5, r8]
            .iter()
            .map(|d| ((r8 - d) / r8) as f32)
            .collect();
        // node in the centre: corners at √2 (→ 0), edges at 1 (→ 1 − 1/√2), itself 1
        let e = (1.0 - 1.0 / r2) as f32;
        let centre = vec![0.0, e, 0.0, e, 1.0, e, 0.0, e, 0.0];
        // node at (2, 1): distances √5 2 √5 / √2 1 √2 / 1 0 1, d_max = √5
        let bottom: Vec<f32> = [r5, 2.0, r5, r2, 1.0, r2, 1.0, 0.0, 1.0]
            .iter()
            .map(|d| ((r5 - d) / r5) as f32)
            .collect();
        for (got, want) in m.iter().zip([corner, centre, bottom]) {
            assert_eq!(got.len(), 9);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
            }
        }
        assert_eq!(m[0][0], 1.0);
        assert_eq!(m[0][8], 0.0);
        assert_eq!(discount_matrix(&[(0, 0)], 1, 1), vec![vec![1.0]]);
    }

    #[test]
    fn nodes_within_five_and_a_half_metres_project_to_their_cells() {
        let g = GridConfig::default();
        // the agent at the origin looking along −x (heading π/2): forward −x, left +z
        let pose = Pose {
            position: [0.0, 0.0, 0.0],
            heading: std::f64::consts::FRAC_PI_2,
        };
        let nodes = [
            [0.0, 0.0, 0.0],  // the agent's cell (5, 5)
            [-2.2, 0.0, 0.0], // 2.2 m ahead → row ⌊5.5 − 2.2⌋ = 3
            [0.0, 0.0, 3.7],  // 3.7 m left → column ⌊5.5 − 3.7⌋ = 1
            [4.0, 0.0, -4.0], // 4 m behind and right: 5.66 m away, out of range
            [5.5, 0.0, 0.0],  // 5.5 m behind: in range, on the grid's edge → clamped to row 10
            [-5.6, 0.0, 0.0], // 5.6 m ahead: out
        ];
        let got = nodes_in_range(&nodes, &pose, &g, NODE_RANGE_M);
        assert_eq!(
            got,
            vec![(0, (5, 5)), (1, (3, 5)), (2, (5, 1)), (4, (10, 5))]
        );
    }

    /// A node in range fills its token's column with its discount; one beyond the range and
    /// every other token stay zero.
    #[test]
    fn node_to_cell_weights_fill_the_columns_of_the_visited_nodes_in_range() {
        let g = GridConfig::default();
        let pose = Pose {
            position: [0.0, 0.0, 0.0],
            heading: 0.0,
        };
        // token 1 at the agent, token 3 2 m ahead, token 2 far away; 4 tokens in all
        let visited = [
            (1, [0.0, 0.0, 0.0]),
            (2, [0.0, 0.0, -20.0]),
            (3, [0.0, 0.0, -2.0]),
        ];
        let w = node_to_cell_weights(&visited, 4, &pose, &g);
        let col = |t: usize| -> Vec<f32> { (0..g.num_cells()).map(|c| w[c * 4 + t]).collect() };
        let want = discount_matrix(&[(5, 5), (3, 5)], g.rows, g.cols);
        assert_eq!(col(1), want[0]);
        assert_eq!(col(3), want[1]);
        assert!(col(0).iter().chain(&col(2)).all(|v| *v == 0.0));
    }
}
