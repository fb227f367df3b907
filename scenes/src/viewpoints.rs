//! The viewpoint graph, like R2R's connectivity graph (SPEC §2): viewpoints on free floor about
//! 1.5–2.5 m apart (doorway centres first, then Poisson-disc samples per room), edges between
//! viewpoints closer than 3.25 m that see each other along a navigable straight line. Reference
//! paths are shortest paths on it; the waypoint predictor takes its training targets from it.

use std::collections::BinaryHeap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::geometry::{r4, P2};
use crate::layout::House;
use crate::navgrid::NavGrid;

/// Minimum spacing between viewpoints.
pub const MIN_SPACING_M: f64 = 1.5;
/// Longest edge.
pub const MAX_EDGE_M: f64 = 3.25;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Viewpoint {
    pub id: String,
    /// Habitat frame, on the floor.
    pub position: [f64; 3],
    pub room: usize,
    /// True for a doorway centre.
    pub door: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ViewpointGraph {
    pub viewpoints: Vec<Viewpoint>,
    /// Undirected edges `(i, j)` with `i < j`, and their Euclidean lengths.
    pub edges: Vec<(usize, usize, f64)>,
}

impl ViewpointGraph {
    pub fn p2(&self, i: usize) -> P2 {
        let p = self.viewpoints[i].position;
        P2::new(p[0], p[2])
    }

    /// Neighbours of viewpoint `i`.
    pub fn neighbours(&self, i: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.edges.iter().filter_map(move |&(a, b, d)| {
            if a == i {
                Some((b, d))
            } else if b == i {
                Some((a, d))
            } else {
                None
            }
        })
    }

    /// Builds the graph of a house on its navigation grid.
    pub fn build(house: &House, grid: &NavGrid, seed: u64) -> ViewpointGraph {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005E_ED0F_u64);
        let mut pts: Vec<(P2, usize, bool)> = vec![];
        for d in &house.doors {
            let c = P2::new(d.centre[0], d.centre[1]);
            if grid.is_navigable(c) {
                pts.push((c, d.rooms[0], true));
            }
        }
        for room in &house.rooms {
            let inner = room.rect.expand(-0.3);
            let mut fails = 0;
            while fails < 300 {
                let p = P2::new(
                    rng.gen_range(inner.x0..inner.x1.max(inner.x0 + 1e-6)),
                    rng.gen_range(inner.z0..inner.z1.max(inner.z0 + 1e-6)),
                );
                let ok = grid.is_navigable(p)
                    && grid.clearance(p) >= 0.25
                    && pts.iter().all(|(q, _, _)| (q - p).norm() >= MIN_SPACING_M);
                if ok {
                    pts.push((P2::new(r4(p.x), r4(p.y)), room.index, false));
                    fails = 0;
                } else {
                    fails += 1;
                }
            }
        }
        let mut edges = vec![];
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                let d = (pts[i].0 - pts[j].0).norm();
                if d < MAX_EDGE_M && grid.line_of_sight(pts[i].0, pts[j].0) {
                    edges.push((i, j, r4(d)));
                }
            }
        }
        // keep the largest connected component
        let n = pts.len();
        let mut comp = vec![usize::MAX; n];
        let mut sizes = vec![];
        for s in 0..n {
            if comp[s] != usize::MAX {
                continue;
            }
            let id = sizes.len();
            let mut stack = vec![s];
            comp[s] = id;
            let mut size = 0;
            while let Some(u) = stack.pop() {
                size += 1;
                for &(a, b, _) in &edges {
                    let v = if a == u {
                        b
                    } else if b == u {
                        a
                    } else {
                        continue;
                    };
                    if comp[v] == usize::MAX {
                        comp[v] = id;
                        stack.push(v);
                    }
                }
            }
            sizes.push(size);
        }
        let best = (0..sizes.len())
            .max_by_key(|&i| (sizes[i], usize::MAX - i))
            .unwrap_or(0);
        let mut remap = vec![usize::MAX; n];
        let mut viewpoints = vec![];
        for (i, (p, room, door)) in pts.iter().enumerate() {
            if comp[i] == best {
                remap[i] = viewpoints.len();
                viewpoints.push(Viewpoint {
                    id: format!("{}_vp{:03}", house.scene_id, viewpoints.len()),
                    position: [p.x, 0.0, p.y],
                    room: house.room_at(*p).unwrap_or(*room),
                    door: *door,
                });
            }
        }
        let edges = edges
            .into_iter()
            .filter(|&(a, _, _)| comp[a] == best)
            .map(|(a, b, d)| (remap[a], remap[b], d))
            .collect();
        ViewpointGraph { viewpoints, edges }
    }

    /// Shortest path (by edge length) from `s` to `t`, as viewpoint indices.
    pub fn shortest_path(&self, s: usize, t: usize) -> Option<Vec<usize>> {
        let n = self.viewpoints.len();
        let mut adj: Vec<Vec<(usize, f64)>> = vec![vec![]; n];
        for &(a, b, d) in &self.edges {
            adj[a].push((b, d));
            adj[b].push((a, d));
        }
        let mut dist = vec![f64::INFINITY; n];
        let mut prev = vec![usize::MAX; n];
        #[derive(PartialEq)]
        struct It(f64, usize);
        impl Eq for It {}
        impl Ord for It {
            fn cmp(&self, o: &Self) -> std::cmp::Ordering {
                o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
            }
        }
        impl PartialOrd for It {
            fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(o))
            }
        }
        let mut heap = BinaryHeap::new();
        dist[s] = 0.0;
        heap.push(It(0.0, s));
        while let Some(It(d, u)) = heap.pop() {
            if d > dist[u] {
                continue;
            }
            if u == t {
                break;
            }
            for &(v, w) in &adj[u] {
                if d + w < dist[v] {
                    dist[v] = d + w;
                    prev[v] = u;
                    heap.push(It(d + w, v));
                }
            }
        }
        if !dist[t].is_finite() {
            return None;
        }
        let mut path = vec![t];
        while *path.last()? != s {
            path.push(prev[*path.last()?]);
        }
        path.reverse();
        Some(path)
    }
}
