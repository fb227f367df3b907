//! The topological map G_t (ETPNav: An et al., "ETPNav: Evolving Topological Planning for
//! Vision-Language Navigation in Continuous Environments", 2023), SPEC §3.
//!
//! Nodes are *visited* (one per decision, at the agent's pose), *ghost* (predicted but not yet
//! visited waypoints, merged when observed again) and one *stop* node. Positions are habitat-frame
//! `[x, y, z]`; features are `Vec<f32>` of the map's feature size. Edges carry no stored weight:
//! an edge's length is always the Euclidean distance between its nodes' current (mean) positions,
//! so a ghost that moves when merged moves its edges with it.
//!
//! Paths run through visited nodes only: a ghost is a leaf (it may be the end of a path, never a
//! step in between; the controller walks visited nodes and then heads for the ghost). The stop node
//! is not part of any path; its graph distance to every node is 0, as ETPNav pads its pairwise
//! distance matrix with zeros for the stop token.
//!
//! Token order, used by every per-token output here: `[stop; visited by id; ghosts by id]`.

use std::collections::BTreeSet;

use candle_core::{bail, Result};

use stbooster_sim::Pose;

use super::frame::world_to_ego;

/// A node's index in the map; stable for the map's life (a removed ghost leaves a gap).
pub type NodeId = usize;
/// The stop node's id.
pub const STOP: NodeId = 0;
/// A position localises onto a visited node at most this far away (ETPNav `loc_noise`), metres.
pub const LOCALIZE_RADIUS_M: f64 = 0.5;
/// A candidate merges into a ghost whose mean position is at most this far away, metres.
pub const GHOST_MERGE_RADIUS_M: f64 = 0.5;
/// The graph distance reported between nodes that no path joins (large but finite, so that the
/// graph-aware attention bias `w·D/30 + b` stays bounded), metres.
pub const UNREACHABLE_M: f64 = 1000.0;
/// Normaliser of the Euclidean and graph distances in the position feature (DUET / ETPNav).
pub const MAX_DIST_M: f64 = 30.0;
/// Normaliser of the path-length feature (DUET / ETPNav).
pub const MAX_STEP: f64 = 10.0;

/// What a node stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    Visited,
    Ghost,
    Stop,
}

/// One node of G_t.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub kind: NodeKind,
    /// Visited: the agent's position; ghost: the mean of `positions`; stop: unused (zeros).
    pub position: [f64; 3],
    /// Every observation of a ghost (merged candidates' positions); `[position]` for a visited node.
    pub positions: Vec<[f64; 3]>,
    /// Visited: the latest panorama feature at this place; ghost: the running mean of the merged
    /// candidates' view features; stop: zeros.
    pub feature: Vec<f32>,
    /// Visited: the decision step that created it; ghosts and stop: 0.
    pub step: usize,
    /// Ghosts: the visited nodes it was observed from (ETPNav's "fronts"), in order, no repeats.
    pub fronts: Vec<NodeId>,
}

/// G_t. Plain data, `Clone`, so Algorithm 1 can update the previous map a second time.
#[derive(Debug, Clone)]
pub struct TopoMap {
    feat_dim: usize,
    nodes: Vec<Option<Node>>,
    adj: Vec<BTreeSet<NodeId>>,
    current: Option<NodeId>,
    step: usize,
}

/// All-pairs shortest paths of a [`TopoMap`], indexed by [`NodeId`].
#[derive(Debug, Clone)]
pub struct ShortestPaths {
    dist: Vec<Vec<f64>>,
    next: Vec<Vec<Option<NodeId>>>,
}

impl ShortestPaths {
    /// Graph distance in metres; [`UNREACHABLE_M`] when no path joins them; 0 to or from stop.
    pub fn distance(&self, a: NodeId, b: NodeId) -> f64 {
        self.dist
            .get(a)
            .and_then(|r| r.get(b))
            .copied()
            .unwrap_or(UNREACHABLE_M)
    }

    /// The nodes of the shortest path `[a, …, b]` (`[a]` when `a == b`); `None` when none exists
    /// or either end is the stop node or a removed ghost.
    pub fn path(&self, a: NodeId, b: NodeId) -> Option<Vec<NodeId>> {
        let n = self.next.len();
        if a == STOP || b == STOP || a >= n || b >= n {
            return None;
        }
        if a == b {
            return (self.dist[a][a] == 0.0).then(|| vec![a]);
        }
        let mut path = vec![a];
        let mut u = a;
        while u != b {
            u = self.next[u][b]?;
            path.push(u);
            if path.len() > n {
                return None;
            }
        }
        Some(path)
    }
}

fn euclid(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl TopoMap {
    /// An empty map (only the stop node) for features of `feat_dim` values.
    pub fn new(feat_dim: usize) -> Self {
        let stop = Node {
            kind: NodeKind::Stop,
            position: [0.0; 3],
            positions: Vec::new(),
            feature: vec![0.0; feat_dim],
            step: 0,
            fronts: Vec::new(),
        };
        TopoMap {
            feat_dim,
            nodes: vec![Some(stop)],
            adj: vec![BTreeSet::new()],
            current: None,
            step: 0,
        }
    }

    pub fn feat_dim(&self) -> usize {
        self.feat_dim
    }

    /// The visited node of the latest [`TopoMap::add_visited`].
    pub fn current(&self) -> Option<NodeId> {
        self.current
    }

    /// The step of the latest [`TopoMap::add_visited`].
    pub fn step(&self) -> usize {
        self.step
    }

    /// A live node.
    pub fn node(&self, id: NodeId) -> Option<&Node> {
        self.nodes.get(id).and_then(Option::as_ref)
    }

    fn ids_of(&self, kind: NodeKind) -> Vec<NodeId> {
        (0..self.nodes.len())
            .filter(|&i| self.node(i).is_some_and(|n| n.kind == kind))
            .collect()
    }

    /// Visited nodes, by id.
    pub fn visited(&self) -> Vec<NodeId> {
        self.ids_of(NodeKind::Visited)
    }

    /// Ghost nodes, by id.
    pub fn ghosts(&self) -> Vec<NodeId> {
        self.ids_of(NodeKind::Ghost)
    }

    /// `[stop; visited; ghosts]`, the token order of every per-token output.
    pub fn token_order(&self) -> Vec<NodeId> {
        let mut order = vec![STOP];
        order.extend(self.visited());
        order.extend(self.ghosts());
        order
    }

    /// The neighbours of a node (the stop node's implicit links are not edges).
    pub fn neighbours(&self, id: NodeId) -> Vec<NodeId> {
        self.adj
            .get(id)
            .map(|s| s.iter().copied().collect())
            .unwrap_or_default()
    }

    /// The length of an edge (Euclidean between the nodes' current positions), if it exists.
    pub fn edge_length(&self, a: NodeId, b: NodeId) -> Option<f64> {
        if !self.adj.get(a)?.contains(&b) {
            return None;
        }
        Some(euclid(self.node(a)?.position, self.node(b)?.position))
    }

    fn add_edge(&mut self, a: NodeId, b: NodeId) {
        if a != b {
            self.adj[a].insert(b);
            self.adj[b].insert(a);
        }
    }

    fn nearest(&self, kind: NodeKind, pos: [f64; 3], radius: f64) -> Option<NodeId> {
        let mut best: Option<(NodeId, f64)> = None;
        for (i, n) in self.nodes.iter().enumerate() {
            let Some(n) = n else { continue };
            if n.kind != kind {
                continue;
            }
            let d = euclid(n.position, pos);
            if d <= radius && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        best.map(|(i, _)| i)
    }

    /// The nearest visited node within [`LOCALIZE_RADIUS_M`] (inclusive) of `pos`.
    pub fn localize(&self, pos: [f64; 3]) -> Option<NodeId> {
        self.nearest(NodeKind::Visited, pos, LOCALIZE_RADIUS_M)
    }

    fn push(&mut self, node: Node) -> NodeId {
        self.nodes.push(Some(node));
        self.adj.push(BTreeSet::new());
        self.nodes.len() - 1
    }

    fn check_feat(&self, feat: &[f32]) -> Result<()> {
        if feat.len() != self.feat_dim {
            bail!(
                "topological map: a feature of {} values, the map holds {}",
                feat.len(),
                self.feat_dim
            );
        }
        Ok(())
    }

    /// Records the agent's decision at `pos`: localises onto an existing visited node (which then
    /// takes the new feature and keeps its creation step) or creates a new one, links it to the
    /// previous current node, and makes it current. Ghosts near `pos` are left alone: the caller
    /// removes the ghost it walked to with [`TopoMap::remove_ghost`], as ETPNav does.
    pub fn add_visited(&mut self, pos: [f64; 3], step: usize, feat: Vec<f32>) -> Result<NodeId> {
        self.check_feat(&feat)?;
        self.step = step;
        let id = match self.localize(pos) {
            Some(id) => {
                if let Some(n) = self.nodes[id].as_mut() {
                    n.feature = feat;
                }
                id
            }
            None => self.push(Node {
                kind: NodeKind::Visited,
                position: pos,
                positions: vec![pos],
                feature: feat,
                step,
                fronts: Vec::new(),
            }),
        };
        if let Some(prev) = self.current {
            self.add_edge(prev, id);
        }
        self.current = Some(id);
        Ok(id)
    }

    /// Adds a candidate waypoint seen from visited node `from`: within [`LOCALIZE_RADIUS_M`] of a
    /// visited node → only an edge to it; else within [`GHOST_MERGE_RADIUS_M`] of a ghost's mean
    /// position → merged into the nearest such ghost (position appended, mean position, running
    /// mean of the features, edge to `from`); else a new ghost. Returns the node it ended up as.
    pub fn add_candidate(&mut self, from: NodeId, pos: [f64; 3], feat: &[f32]) -> Result<NodeId> {
        if !self.node(from).is_some_and(|n| n.kind == NodeKind::Visited) {
            bail!("topological map: candidate added from node {from}, which is not a visited node");
        }
        self.check_feat(feat)?;
        if let Some(v) = self.localize(pos) {
            self.add_edge(from, v);
            return Ok(v);
        }
        if let Some(g) = self.nearest(NodeKind::Ghost, pos, GHOST_MERGE_RADIUS_M) {
            if let Some(n) = self.nodes[g].as_mut() {
                n.positions.push(pos);
                let k = n.positions.len() as f64;
                for (axis, m) in n.position.iter_mut().enumerate() {
                    *m = n.positions.iter().map(|p| p[axis]).sum::<f64>() / k;
                }
                let k = k as f32;
                for (m, &x) in n.feature.iter_mut().zip(feat) {
                    *m += (x - *m) / k;
                }
                if !n.fronts.contains(&from) {
                    n.fronts.push(from);
                }
            }
            self.add_edge(from, g);
            return Ok(g);
        }
        let g = self.push(Node {
            kind: NodeKind::Ghost,
            position: pos,
            positions: vec![pos],
            feature: feat.to_vec(),
            step: 0,
            fronts: vec![from],
        });
        self.add_edge(from, g);
        Ok(g)
    }

    /// Removes an earlier visited node and its edges (the robustness study's memory decay, SPEC
    /// §6); the current node is never removed. Returns whether it was removed.
    pub fn remove_visited(&mut self, id: NodeId) -> bool {
        if Some(id) == self.current || !self.node(id).is_some_and(|n| n.kind == NodeKind::Visited) {
            return false;
        }
        self.detach(id);
        true
    }

    /// Removes a ghost and its edges (the agent walked to it). Returns whether it was a ghost.
    pub fn remove_ghost(&mut self, id: NodeId) -> bool {
        if !self.node(id).is_some_and(|n| n.kind == NodeKind::Ghost) {
            return false;
        }
        self.detach(id);
        true
    }

    /// Drops node `id` and every edge to it.
    fn detach(&mut self, id: NodeId) {
        self.nodes[id] = None;
        for v in std::mem::take(&mut self.adj[id]) {
            self.adj[v].remove(&id);
        }
    }

    /// All-pairs shortest paths: Floyd–Warshall over the edges with only visited nodes allowed as
    /// intermediate nodes (ghosts are leaves). Unreachable pairs read [`UNREACHABLE_M`]; the stop
    /// node is at distance 0 from everything and on no path.
    pub fn shortest_paths(&self) -> ShortestPaths {
        let n = self.nodes.len();
        let mut dist = vec![vec![f64::INFINITY; n]; n];
        let mut next = vec![vec![None; n]; n];
        for i in 0..n {
            if self.node(i).is_none() {
                continue;
            }
            dist[i][i] = 0.0;
            for &j in &self.adj[i] {
                if let Some(w) = self.edge_length(i, j) {
                    dist[i][j] = w;
                    next[i][j] = Some(j);
                }
            }
        }
        for k in self.visited() {
            for i in 0..n {
                if dist[i][k].is_infinite() || i == k {
                    continue;
                }
                for j in 0..n {
                    let d = dist[i][k] + dist[k][j];
                    if d < dist[i][j] {
                        dist[i][j] = d;
                        next[i][j] = next[i][k];
                    }
                }
            }
        }
        for (i, row) in dist.iter_mut().enumerate() {
            for (j, d) in row.iter_mut().enumerate() {
                if i == STOP || j == STOP {
                    *d = 0.0;
                } else if d.is_infinite() {
                    *d = UNREACHABLE_M;
                }
            }
        }
        ShortestPaths { dist, next }
    }

    /// The shortest path `[from, …, to]` (see [`ShortestPaths::path`]).
    pub fn path(&self, from: NodeId, to: NodeId) -> Option<Vec<NodeId>> {
        self.shortest_paths().path(from, to)
    }

    /// Graph distances between all tokens, `[n, n]` row-major in token order, metres.
    pub fn pair_distances(&self) -> Vec<f32> {
        let sp = self.shortest_paths();
        let order = self.token_order();
        order
            .iter()
            .flat_map(|&a| order.iter().map(move |&b| (a, b)))
            .map(|(a, b)| sp.distance(a, b) as f32)
            .collect()
    }

    /// The 7-d position feature of every token, in token order, seen from the agent at `pose`
    /// standing on visited node `cur`:
    /// `[sin h, cos h, sin e, cos e, euclid/30, graph/30, steps/10]` where `h` is the node's ego
    /// angle (counter-clockwise from the agent's forward, `atan2(left, fwd)`; 0 for a node at the
    /// agent's position), `e` the elevation `atan2(Δy, horizontal distance)` between the agent's
    /// and the node's positions (0 on a flat floor), `euclid` the 3-d Euclidean distance, `graph`
    /// the graph distance from `cur`, and `steps` the number of nodes on the shortest path from
    /// `cur` to the node, both ends included (1 for `cur` itself, 2 for a neighbour).
    ///
    /// The last entry is our reading of ETPNav's `shortest_step` (`len(nx path)`, which counts the
    /// path's nodes); it is *not* the time since the node was created: that is the separate step
    /// embedding ([`TopoMap::step_ids`]). An unreachable node gets `steps` = 0 and the graph
    /// distance [`UNREACHABLE_M`]. The stop token's feature is all zeros (ETPNav).
    pub fn position_features(&self, cur: NodeId, pose: &Pose) -> Vec<[f32; 7]> {
        let sp = self.shortest_paths();
        self.token_order()
            .into_iter()
            .map(|id| {
                let Some(node) = self.node(id).filter(|n| n.kind != NodeKind::Stop) else {
                    return [0.0; 7];
                };
                let (fwd, left) = world_to_ego(pose.position, pose.heading, node.position);
                let horiz = fwd.hypot(left);
                let h = if horiz > 0.0 { left.atan2(fwd) } else { 0.0 };
                let dy = node.position[1] - pose.position[1];
                let e = dy.atan2(horiz);
                let eu = euclid(node.position, pose.position);
                let g = sp.distance(cur, id);
                let steps = sp.path(cur, id).map_or(0, |p| p.len());
                [
                    h.sin() as f32,
                    h.cos() as f32,
                    e.sin() as f32,
                    e.cos() as f32,
                    (eu / MAX_DIST_M) as f32,
                    (g / MAX_DIST_M) as f32,
                    (steps as f64 / MAX_STEP) as f32,
                ]
            })
            .collect()
    }

    /// Step-embedding ids in token order: a visited node's creation step plus `first` (1:
    /// DUET's and ETPNav's `t + 1`, so that no visited node shares the id of the ghosts and the
    /// stop node, 0; 0: the legacy ids of the checkpoints trained before, `model.step_ids`).
    pub fn step_ids(&self, first: usize) -> Vec<usize> {
        self.token_order()
            .into_iter()
            .map(|id| match self.node(id) {
                Some(n) if n.kind == NodeKind::Visited => n.step + first,
                _ => 0,
            })
            .collect()
    }

    /// Node features in token order, `[n, feat_dim]` row-major (stop: zeros).
    pub fn token_features(&self) -> Vec<f32> {
        self.token_order()
            .into_iter()
            .filter_map(|id| self.node(id))
            .flat_map(|n| n.feature.iter().copied())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What used to assert is an error naming the fault.
    #[test]
    fn a_wrong_feature_size_or_a_candidate_from_a_ghost_is_an_error() {
        let mut t = TopoMap::new(2);
        let e = t.add_visited([0.0; 3], 0, vec![0.0; 3]).unwrap_err();
        assert!(
            e.to_string()
                .contains("a feature of 3 values, the map holds 2"),
            "{e}"
        );
        let v = t.add_visited([0.0; 3], 0, vec![0.0; 2]).unwrap();
        let g = t.add_candidate(v, [3.0, 0.0, 0.0], &[0.0; 2]).unwrap();
        let e = t.add_candidate(g, [6.0, 0.0, 0.0], &[0.0; 2]).unwrap_err();
        assert!(e.to_string().contains("which is not a visited node"), "{e}");
        assert!(t.add_candidate(v, [0.0, 0.0, 3.0], &[0.0; 1]).is_err());
    }

    fn p(x: f64, z: f64) -> [f64; 3] {
        [x, 0.0, z]
    }

    #[test]
    fn memory_decay_removes_earlier_visited_nodes_only() {
        let mut m = TopoMap::new(1);
        let a = m.add_visited(p(0.0, 0.0), 0, vec![0.0]).unwrap();
        let b = m.add_visited(p(2.0, 0.0), 1, vec![0.0]).unwrap();
        assert!(!m.remove_visited(b), "the current node stays");
        assert!(m.remove_visited(a));
        assert_eq!(m.visited(), vec![b]);
        assert!(m.neighbours(b).is_empty());
    }

    #[test]
    fn localisation_threshold_is_half_a_metre() {
        let mut m = TopoMap::new(2);
        let a = m.add_visited(p(0.0, 0.0), 0, vec![1.0, 1.0]).unwrap();
        assert_eq!(m.localize(p(0.49, 0.0)), Some(a));
        assert_eq!(m.localize(p(0.0, -0.51)), None);
        // a decision 0.49 m away reuses the node (new feature, creation step kept) ...
        assert_eq!(m.add_visited(p(0.0, 0.49), 3, vec![2.0, 2.0]).unwrap(), a);
        assert_eq!(m.node(a).unwrap().feature, vec![2.0, 2.0]);
        assert_eq!(m.node(a).unwrap().step, 0);
        assert_eq!(m.visited(), vec![a]);
        // ... one 0.51 m away is a new node linked to the previous one
        let b = m.add_visited(p(0.51, 0.0), 4, vec![0.0, 0.0]).unwrap();
        assert_ne!(a, b);
        assert!((m.edge_length(a, b).unwrap() - 0.51).abs() < 1e-12);
        assert_eq!(m.current(), Some(b));
    }

    #[test]
    fn ghosts_merge_within_half_a_metre_of_their_mean() {
        let mut m = TopoMap::new(2);
        let a = m.add_visited(p(0.0, 0.0), 0, vec![0.0, 0.0]).unwrap();
        let g = m.add_candidate(a, p(2.0, 0.0), &[1.0, 0.0]).unwrap();
        assert_eq!(m.node(g).unwrap().kind, NodeKind::Ghost);
        let g2 = m.add_candidate(a, p(2.49, 0.0), &[0.0, 1.0]).unwrap();
        assert_eq!(g2, g, "0.49 m from the mean merges");
        let n = m.node(g).unwrap();
        assert_eq!(n.positions.len(), 2);
        assert!((n.position[0] - 2.245).abs() < 1e-12);
        assert_eq!(n.feature, vec![0.5, 0.5]);
        // 0.51 m from the mean (2.245) does not merge
        let g3 = m.add_candidate(a, p(2.755, 0.0), &[0.0, 0.0]).unwrap();
        assert_ne!(g3, g);
        assert_eq!(m.ghosts(), vec![g, g3]);
        // a third observation: running mean of three, mean of three positions
        let b = m.add_visited(p(0.0, -1.0), 1, vec![0.0, 0.0]).unwrap();
        assert_eq!(m.add_candidate(b, p(2.0, 0.3), &[4.0, 4.0]).unwrap(), g);
        let n = m.node(g).unwrap();
        assert!((n.position[0] - (2.0 + 2.49 + 2.0) / 3.0).abs() < 1e-12);
        assert!((n.position[2] - 0.1).abs() < 1e-12);
        assert!((n.feature[0] - 5.0 / 3.0).abs() < 1e-6 && (n.feature[1] - 5.0 / 3.0).abs() < 1e-6);
        assert_eq!(n.fronts, vec![a, b]);
        // the edge follows the mean position
        let want = ((n.position[0]).powi(2) + (n.position[2] + 1.0).powi(2)).sqrt();
        assert!((m.edge_length(b, g).unwrap() - want).abs() < 1e-12);
    }

    #[test]
    fn candidates_on_visited_nodes_become_edges() {
        let mut m = TopoMap::new(1);
        let a = m.add_visited(p(0.0, 0.0), 0, vec![0.0]).unwrap();
        let b = m.add_visited(p(3.0, 0.0), 1, vec![0.0]).unwrap();
        let c = m.add_visited(p(3.0, 3.0), 2, vec![0.0]).unwrap();
        assert_eq!(m.edge_length(a, c), None);
        assert_eq!(m.add_candidate(c, p(0.4, 0.0), &[5.0]).unwrap(), a);
        assert!(m.ghosts().is_empty());
        assert_eq!(m.edge_length(c, a), Some(18f64.sqrt()));
        // a candidate on the current node itself changes nothing
        assert_eq!(m.add_candidate(c, p(3.1, 3.0), &[5.0]).unwrap(), c);
        assert_eq!(m.neighbours(c), vec![a, b]);
    }

    /// A hand graph: visited a(0,0) – b(3,0) – c(3,4), a – d(0,4) – c; ghost g at (6,0) seen from
    /// b; ghost h at (0,8) seen from d.
    fn hand_graph() -> (TopoMap, [NodeId; 6]) {
        let mut m = TopoMap::new(1);
        let a = m.add_visited(p(0.0, 0.0), 0, vec![1.0]).unwrap();
        let b = m.add_visited(p(3.0, 0.0), 1, vec![2.0]).unwrap();
        let c = m.add_visited(p(3.0, 4.0), 2, vec![3.0]).unwrap();
        let d = m.add_visited(p(0.0, 4.0), 3, vec![4.0]).unwrap();
        m.add_candidate(d, p(0.0, 0.2), &[0.0]).unwrap(); // closes the loop d – a
        let g = m.add_candidate(b, p(6.0, 0.0), &[7.0]).unwrap();
        let h = m.add_candidate(d, p(0.0, 8.0), &[8.0]).unwrap();
        (m, [a, b, c, d, g, h])
    }

    #[test]
    fn shortest_paths_on_a_hand_graph() {
        let (m, [a, b, c, d, g, h]) = hand_graph();
        let sp = m.shortest_paths();
        assert_eq!(sp.distance(a, c), 7.0); // a–b–c = 3 + 4 = a–d–c = 4 + 3
        assert_eq!(sp.distance(b, d), 7.0); // no diagonal edge
        assert_eq!(sp.distance(a, g), 6.0);
        assert_eq!(sp.path(a, g), Some(vec![a, b, g]));
        assert_eq!(sp.distance(g, h), 3.0 + 3.0 + 4.0 + 4.0);
        assert_eq!(sp.path(c, h), Some(vec![c, d, h]));
        assert_eq!(sp.path(a, a), Some(vec![a]));
        assert_eq!(sp.distance(STOP, c), 0.0);
        assert_eq!(sp.path(STOP, c), None);
        // a ghost is never a step between visited nodes: a visited node e at (9, 0), cut off from
        // the rest and joined to it only through ghost g (an edge e – g), stays unreachable
        let mut m2 = m.clone();
        m2.current = None;
        let e = m2.add_visited(p(9.0, 0.0), 4, vec![0.0]).unwrap();
        assert_eq!(m2.add_candidate(e, p(6.0, 0.0), &[0.0]).unwrap(), g);
        let sp2 = m2.shortest_paths();
        assert_eq!(sp2.distance(a, e), UNREACHABLE_M);
        assert_eq!(sp2.path(a, e), None);
        assert!((sp2.distance(e, g) - 3.0).abs() < 1e-12);
        // removing a ghost removes its edges
        assert!(m2.remove_ghost(g));
        assert!(!m2.remove_ghost(a));
        assert_eq!(m2.neighbours(b), vec![a, c]);
        assert_eq!(m2.ghosts(), vec![h]);
        // token order and the pairwise matrix
        assert_eq!(m.token_order(), vec![STOP, a, b, c, d, g, h]);
        let pd = m.pair_distances();
        assert_eq!(pd.len(), 49);
        assert_eq!(pd[7 + 5], 6.0);
        assert_eq!(pd[6], 0.0);
    }

    /// Step id 0 is the ghosts' and the stop node's; the first decision's visited node must not
    /// share it, or the step embedding cannot tell it from a ghost (DUET counts steps from 1).
    #[test]
    fn no_visited_node_shares_the_ghost_and_stop_step_id() {
        let mut m = TopoMap::new(1);
        let a = m.add_visited(p(0.0, 0.0), 0, vec![0.0]).unwrap();
        m.add_candidate(a, p(2.0, 0.0), &[0.0]).unwrap();
        let b = m.add_visited(p(0.0, 3.0), 1, vec![0.0]).unwrap();
        let order = m.token_order();
        let ids = m.step_ids(1);
        let id_of = |n: NodeId| ids[order.iter().position(|&o| o == n).unwrap()];
        let ghost_id = ids[order.len() - 1];
        assert_eq!((id_of(STOP), ghost_id), (0, 0));
        assert_eq!((id_of(a), id_of(b)), (1, 2));
    }

    #[test]
    fn position_features_by_hand() {
        let (m, [a, b, _c, _d, g, h]) = hand_graph();
        // the agent stands on a, heading θ = π/2 (looking along −x)
        let pose = Pose {
            position: p(0.0, 0.0),
            heading: std::f64::consts::FRAC_PI_2,
        };
        let f = m.position_features(a, &pose);
        let order = m.token_order();
        let at = |id| f[order.iter().position(|&o| o == id).unwrap()];
        assert_eq!(at(STOP), [0.0; 7]);
        let close = |x: [f32; 7], y: [f32; 7]| {
            assert!(
                x.iter().zip(&y).all(|(u, v)| (u - v).abs() < 1e-6),
                "{x:?} vs {y:?}"
            )
        };
        // a itself: ego angle 0, distance 0, path [a]
        close(at(a), [0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.1]);
        // b at +x = straight behind (ego angle π): sin 0, cos −1; 3 m; path [a, b]
        close(at(b), [0.0, -1.0, 0.0, 1.0, 0.1, 0.1, 0.2]);
        // g at +x 6 m behind; path [a, b, g]
        close(at(g), [0.0, -1.0, 0.0, 1.0, 0.2, 0.2, 0.3]);
        // h at +z 8 m: forward is −x, left is +z → ego angle +π/2; path [a, d, h] = 4 + 4
        close(at(h), [1.0, 0.0, 0.0, 1.0, 8.0 / 30.0, 8.0 / 30.0, 0.3]);
        assert_eq!(m.step_ids(1), vec![0, 1, 2, 3, 4, 0, 0]);
        // the legacy ids of the checkpoints trained before the fix
        assert_eq!(m.step_ids(0), vec![0, 0, 1, 2, 3, 0, 0]);
        assert_eq!(m.token_features(), vec![0.0, 1.0, 2.0, 3.0, 4.0, 7.0, 8.0]);
        // elevation: a node 1 m up and 1 m ahead is at 45°
        let mut m2 = TopoMap::new(1);
        let o = m2.add_visited(p(0.0, 0.0), 0, vec![0.0]).unwrap();
        let up = m2.add_candidate(o, [0.0, 1.0, -1.0], &[0.0]).unwrap();
        let pose = Pose {
            position: p(0.0, 0.0),
            heading: 0.0,
        };
        let f = m2.position_features(o, &pose);
        assert_eq!(m2.token_order()[2], up);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        close(
            f[2],
            [0.0, 1.0, s, s, 2f32.sqrt() / 30.0, 2f32.sqrt() / 30.0, 0.2],
        );
    }
}
