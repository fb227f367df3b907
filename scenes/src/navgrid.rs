//! The navigation grid (SPEC §2): an occupancy grid of the floor, inflated by the agent radius,
//! with geodesic distances and the shortest-path follower computed on it in Rust.
//!
//! Cells: column `c` runs along +x, row `r` along +z (habitat frame); cell `(r, c)` has its centre at
//! `(origin.x + (c + ½)·cell, origin.z + (r + ½)·cell)`. Geodesic distance: Dijkstra over a
//! 16-neighbourhood (with the cells a move sweeps checked) from the goal, then the path down that
//! field is shortened by line-of-sight string pulling, and its length is measured between the
//! exact continuous end points. Unreachable points are `f64::INFINITY`, as in habitat.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::episodes::Episode;
use crate::error::{Result, SceneError};
use crate::geometry::{heading_of, heading_vector, wrap_angle, Footprint, Rect, P2};

/// `nav_meta.json` beside `nav.png`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavMeta {
    /// Habitat-frame position of the grid's corner `(x, y, z)`; y is the floor height.
    pub origin: [f64; 3],
    pub cell_size_m: f64,
    pub width: usize,
    pub height: usize,
    pub agent_radius_m: f64,
    /// A human-readable note on the axes.
    pub frame: String,
}

/// Low-level actions, with VLN-CE's integer codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Action {
    Stop = 0,
    Forward = 1,
    TurnLeft = 2,
    TurnRight = 3,
}

impl Action {
    pub fn code(self) -> u8 {
        self as u8
    }
    pub fn from_code(c: i64) -> Option<Action> {
        match c {
            0 => Some(Action::Stop),
            1 => Some(Action::Forward),
            2 => Some(Action::TurnLeft),
            3 => Some(Action::TurnRight),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
struct Field {
    goal_cell: usize,
    dist: Vec<f32>,
}

/// An occupancy grid with geodesic queries.
#[derive(Debug, Clone)]
pub struct NavGrid {
    pub meta: NavMeta,
    free: Vec<bool>,
    /// Distance (m) from each cell centre to the nearest occupied cell centre (chamfer).
    clearance: Vec<f32>,
    cache: Vec<Field>,
}

const FIELD_CACHE: usize = 24;

#[derive(Copy, Clone, PartialEq)]
struct HeapItem(f32, usize);
impl Eq for HeapItem {}
impl Ord for HeapItem {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Moves of the 16-neighbourhood with the intermediate cells they sweep.
const MOVES: [(i32, i32); 16] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
    (2, 1),
    (2, -1),
    (-2, 1),
    (-2, -1),
    (1, 2),
    (1, -2),
    (-1, 2),
    (-1, -2),
];

impl NavGrid {
    /// Rasterises obstacle footprints: a cell is free when its centre lies inside `area` and
    /// farther than `agent_radius_m` from every obstacle.
    pub fn rasterize(
        area: Rect,
        obstacles: &[Footprint],
        cell_size_m: f64,
        agent_radius_m: f64,
        margin_m: f64,
    ) -> NavGrid {
        let origin = [area.x0 - margin_m, 0.0, area.z0 - margin_m];
        let width = ((area.width() + 2.0 * margin_m) / cell_size_m).ceil() as usize;
        let height = ((area.depth() + 2.0 * margin_m) / cell_size_m).ceil() as usize;
        let meta = NavMeta {
            origin,
            cell_size_m,
            width,
            height,
            agent_radius_m,
            frame: "habitat frame; column c -> +x, row r -> +z; cell (r, c) centre = (origin[0] + (c + 0.5) * cell_size_m, origin[2] + (r + 0.5) * cell_size_m)".into(),
        };
        let mut free = vec![false; width * height];
        for r in 0..height {
            for c in 0..width {
                let p = P2::new(
                    origin[0] + (c as f64 + 0.5) * cell_size_m,
                    origin[2] + (r as f64 + 0.5) * cell_size_m,
                );
                free[r * width + c] = area.contains(p);
            }
        }
        for o in obstacles {
            let b = o.bounds().expand(agent_radius_m + cell_size_m);
            let c0 = (((b.x0 - origin[0]) / cell_size_m).floor().max(0.0)) as usize;
            let c1 = (((b.x1 - origin[0]) / cell_size_m).ceil() as usize).min(width);
            let r0 = (((b.z0 - origin[2]) / cell_size_m).floor().max(0.0)) as usize;
            let r1 = (((b.z1 - origin[2]) / cell_size_m).ceil() as usize).min(height);
            for r in r0..r1 {
                for c in c0..c1 {
                    let p = P2::new(
                        origin[0] + (c as f64 + 0.5) * cell_size_m,
                        origin[2] + (r as f64 + 0.5) * cell_size_m,
                    );
                    if o.distance(p) <= agent_radius_m {
                        free[r * width + c] = false;
                    }
                }
            }
        }
        NavGrid::from_parts(meta, free)
    }

    fn from_parts(meta: NavMeta, free: Vec<bool>) -> NavGrid {
        let clearance = chamfer(&free, meta.width, meta.height, meta.cell_size_m as f32);
        NavGrid {
            meta,
            free,
            clearance,
            cache: vec![],
        }
    }

    /// Writes `nav.png` (free = 255) and `nav_meta.json` into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let png = dir.join("nav.png");
        let img =
            image::GrayImage::from_fn(self.meta.width as u32, self.meta.height as u32, |c, r| {
                image::Luma([if self.free[r as usize * self.meta.width + c as usize] {
                    255
                } else {
                    0
                }])
            });
        img.save(&png).map_err(|e| SceneError::Image {
            path: png.clone(),
            message: e.to_string(),
        })?;
        let meta_path = dir.join("nav_meta.json");
        let text = serde_json::to_string_pretty(&self.meta).map_err(|e| SceneError::Json {
            path: meta_path.clone(),
            field: "(root)".into(),
            message: e.to_string(),
        })?;
        std::fs::write(&meta_path, text + "\n").map_err(|e| SceneError::io(&meta_path, e))
    }

    /// Loads `nav.png` + `nav_meta.json` from a scene directory.
    pub fn load(dir: &Path) -> Result<NavGrid> {
        let meta_path = dir.join("nav_meta.json");
        let meta: NavMeta = crate::episodes::read_json(&meta_path)?;
        if !(meta.cell_size_m > 0.0 && meta.cell_size_m <= 0.1) {
            return Err(SceneError::Invalid {
                path: meta_path,
                field: "cell_size_m".into(),
                value: meta.cell_size_m.to_string(),
                message: "must be in (0, 0.1] metres".into(),
            });
        }
        let png = dir.join("nav.png");
        let img = image::open(&png)
            .map_err(|e| SceneError::Image {
                path: png.clone(),
                message: e.to_string(),
            })?
            .to_luma8();
        if img.width() as usize != meta.width || img.height() as usize != meta.height {
            return Err(SceneError::Invalid {
                path: meta_path,
                field: "width/height".into(),
                value: format!("{}x{}", meta.width, meta.height),
                message: format!("nav.png is {}x{}", img.width(), img.height()),
            });
        }
        let free = img.pixels().map(|p| p.0[0] >= 128).collect();
        Ok(NavGrid::from_parts(meta, free))
    }

    pub fn cell_of(&self, p: P2) -> Option<(usize, usize)> {
        let c = ((p.x - self.meta.origin[0]) / self.meta.cell_size_m).floor();
        let r = ((p.y - self.meta.origin[2]) / self.meta.cell_size_m).floor();
        // `!(≥ 0)` also refuses NaN, which `as usize` would turn into cell 0
        if !(c >= 0.0 && r >= 0.0)
            || c as usize >= self.meta.width
            || r as usize >= self.meta.height
        {
            return None;
        }
        Some((r as usize, c as usize))
    }

    pub fn cell_centre(&self, r: usize, c: usize) -> P2 {
        P2::new(
            self.meta.origin[0] + (c as f64 + 0.5) * self.meta.cell_size_m,
            self.meta.origin[2] + (r as f64 + 0.5) * self.meta.cell_size_m,
        )
    }

    /// Whether the agent may stand at `p`.
    pub fn is_navigable(&self, p: P2) -> bool {
        self.cell_of(p)
            .is_some_and(|(r, c)| self.free[r * self.meta.width + c])
    }

    pub fn is_free_cell(&self, r: usize, c: usize) -> bool {
        self.free[r * self.meta.width + c]
    }

    /// Clearance (m) of the cell under `p` to the nearest blocked cell.
    pub fn clearance(&self, p: P2) -> f64 {
        self.cell_of(p)
            .map_or(0.0, |(r, c)| self.clearance[r * self.meta.width + c] as f64)
    }

    pub fn free_count(&self) -> usize {
        self.free.iter().filter(|f| **f).count()
    }

    /// The grid's area on the floor, `(x0, z0, x1, z1)` in metres (habitat frame).
    pub fn extent(&self) -> (f64, f64, f64, f64) {
        let [x0, _, z0] = self.meta.origin;
        let cell = self.meta.cell_size_m;
        (
            x0,
            z0,
            x0 + self.meta.width as f64 * cell,
            z0 + self.meta.height as f64 * cell,
        )
    }

    /// Whether the floor point `p` lies on the grid's area grown by `margin_m` on every side
    /// (`false` for a point that is not finite).
    pub fn covers(&self, p: P2, margin_m: f64) -> bool {
        let (x0, z0, x1, z1) = self.extent();
        p.x.is_finite()
            && p.y.is_finite()
            && p.x >= x0 - margin_m
            && p.x <= x1 + margin_m
            && p.y >= z0 - margin_m
            && p.y <= z1 + margin_m
    }

    /// The first of an episode's positions (start, goals, reference path) that lies off this
    /// grid's area grown by `margin_m`: its field (`goals[0].position`) and value. An episode
    /// whose positions are outside its scene cannot run; the simulator refuses it at reset.
    pub fn outside_episode(&self, ep: &Episode, margin_m: f64) -> Option<(String, [f64; 3])> {
        let on = |q: &[f64; 3]| self.covers(P2::new(q[0], q[2]), margin_m);
        if !on(&ep.start_position) {
            return Some(("start_position".into(), ep.start_position));
        }
        if let Some((i, g)) = ep.goals.iter().enumerate().find(|(_, g)| !on(&g.position)) {
            return Some((format!("goals[{i}].position"), g.position));
        }
        ep.reference_path
            .iter()
            .enumerate()
            .find(|(_, q)| !on(q))
            .map(|(i, q)| (format!("reference_path[{i}]"), *q))
    }

    /// The nearest navigable cell centre to `p` within `max_m`, or `p` itself when navigable;
    /// `None` for a point farther than `max_m` from the grid (or not finite).
    pub fn snap(&self, p: P2, max_m: f64) -> Option<P2> {
        if self.is_navigable(p) {
            return Some(p);
        }
        if max_m.is_nan() || max_m < 0.0 || !self.covers(p, max_m) {
            return None;
        }
        let cell = self.meta.cell_size_m;
        // `p` is within `max_m` of the grid, so these are bounded; the window is clipped to it
        let k = (max_m / cell).ceil();
        let (rf, cf) = (
            ((p.y - self.meta.origin[2]) / cell).floor(),
            ((p.x - self.meta.origin[0]) / cell).floor(),
        );
        let rows =
            ((rf - k).max(0.0) as usize)..=((rf + k).min(self.meta.height as f64 - 1.0) as usize);
        let cols =
            ((cf - k).max(0.0) as usize)..=((cf + k).min(self.meta.width as f64 - 1.0) as usize);
        let mut best: Option<(f64, P2)> = None;
        for r in rows {
            for c in cols.clone() {
                if r >= self.meta.height
                    || c >= self.meta.width
                    || !self.free[r * self.meta.width + c]
                {
                    continue;
                }
                let q = self.cell_centre(r, c);
                let d = (q - p).norm();
                if d <= max_m && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, q));
                }
            }
        }
        best.map(|(_, q)| q)
    }

    /// Whether the straight segment `a → b` stays on navigable cells.
    pub fn line_of_sight(&self, a: P2, b: P2) -> bool {
        let step = self.meta.cell_size_m * 0.25;
        let n = ((b - a).norm() / step).ceil().max(1.0) as usize;
        (0..=n).all(|i| self.is_navigable(a + (b - a) * (i as f64 / n as f64)))
    }

    /// The distance field toward `goal_cell`, from the cache or computed (and cached).
    fn field(&mut self, goal_cell: usize) -> &Field {
        if let Some(i) = self.cache.iter().position(|f| f.goal_cell == goal_cell) {
            let f = self.cache.remove(i);
            self.cache.push(f);
        } else {
            let f = self.dijkstra(goal_cell);
            if self.cache.len() >= FIELD_CACHE {
                self.cache.remove(0);
            }
            self.cache.push(f);
        }
        self.cache.last().expect("just pushed")
    }

    fn move_ok(&self, r: usize, c: usize, dr: i32, dc: i32) -> Option<usize> {
        let (w, h) = (self.meta.width as i32, self.meta.height as i32);
        let (nr, nc) = (r as i32 + dr, c as i32 + dc);
        if nr < 0 || nc < 0 || nr >= h || nc >= w {
            return None;
        }
        let ok = |rr: i32, cc: i32| self.free[(rr * w + cc) as usize];
        if !ok(nr, nc) {
            return None;
        }
        // the cells a diagonal or knight move sweeps
        if dr.abs() + dc.abs() >= 2 {
            let (sr, sc) = (dr.signum(), dc.signum());
            if dr.abs() == 1 && dc.abs() == 1 {
                if !ok(r as i32 + sr, c as i32) || !ok(r as i32, c as i32 + sc) {
                    return None;
                }
            } else if dr.abs() == 2 {
                if !ok(r as i32 + sr, c as i32) || !ok(r as i32 + sr, c as i32 + sc) {
                    return None;
                }
            } else if !ok(r as i32, c as i32 + sc) || !ok(r as i32 + sr, c as i32 + sc) {
                return None;
            }
        }
        Some((nr * w + nc) as usize)
    }

    fn dijkstra(&self, goal_cell: usize) -> Field {
        let w = self.meta.width;
        let cell = self.meta.cell_size_m as f32;
        let mut dist = vec![f32::INFINITY; self.free.len()];
        let mut heap = BinaryHeap::new();
        dist[goal_cell] = 0.0;
        heap.push(HeapItem(0.0, goal_cell));
        let costs: Vec<f32> = MOVES
            .iter()
            .map(|&(a, b)| ((a * a + b * b) as f32).sqrt() * cell)
            .collect();
        while let Some(HeapItem(d, i)) = heap.pop() {
            if d > dist[i] {
                continue;
            }
            let (r, c) = (i / w, i % w);
            for (k, &(dr, dc)) in MOVES.iter().enumerate() {
                if let Some(j) = self.move_ok(r, c, dr, dc) {
                    let nd = d + costs[k];
                    if nd < dist[j] {
                        dist[j] = nd;
                        heap.push(HeapItem(nd, j));
                    }
                }
            }
        }
        Field { goal_cell, dist }
    }

    /// The shortest path `from → to` as a polyline of continuous points (string-pulled), or
    /// `None` when `to` is unreachable from `from`. Both ends are snapped to the grid within 0.3 m.
    pub fn shortest_path(&mut self, from: P2, to: P2) -> Option<Vec<P2>> {
        let from = self.snap(from, 0.3)?;
        let to = self.snap(to, 0.3)?;
        let (gr, gc) = self.cell_of(to)?;
        let (sr, sc) = self.cell_of(from)?;
        let w = self.meta.width;
        let goal = gr * w + gc;
        let start = sr * w + sc;
        let cells: Vec<usize> = {
            self.field(goal);
            // the field just used is the cache's last entry; read it in place (no copy: this
            // runs on every follower step)
            let f = &self
                .cache
                .last()
                .expect("field() caches what it returns")
                .dist;
            if !f[start].is_finite() {
                return None;
            }
            let mut cells = vec![start];
            let mut cur = start;
            while cur != goal {
                let (r, c) = (cur / w, cur % w);
                let mut best = (f[cur], cur);
                for &(dr, dc) in MOVES.iter() {
                    if let Some(j) = self.move_ok(r, c, dr, dc) {
                        let step =
                            ((dr * dr + dc * dc) as f32).sqrt() * self.meta.cell_size_m as f32;
                        let v = f[j] + step;
                        if (v - f[cur]).abs() < 1e-3 && f[j] < best.0 {
                            best = (f[j], j);
                        }
                    }
                }
                if best.1 == cur {
                    break;
                }
                cur = best.1;
                cells.push(cur);
            }
            cells
        };
        let mut raw: Vec<P2> = Vec::with_capacity(cells.len() + 2);
        raw.push(from);
        raw.extend(
            cells
                .iter()
                .skip(1)
                .take(cells.len().saturating_sub(2))
                .map(|&i| self.cell_centre(i / w, i % w)),
        );
        raw.push(to);
        Some(self.string_pull(&raw))
    }

    fn string_pull(&self, raw: &[P2]) -> Vec<P2> {
        let mut out = vec![raw[0]];
        let mut anchor = 0;
        let mut i = 1;
        while i < raw.len() {
            // advance as far as the anchor still sees
            let mut j = i;
            while j + 1 < raw.len() && self.line_of_sight(raw[anchor], raw[j + 1]) {
                j += 1;
            }
            out.push(raw[j]);
            anchor = j;
            i = j + 1;
        }
        out
    }

    /// Geodesic distance in metres (`INFINITY` when unreachable).
    pub fn geodesic_distance(&mut self, from: P2, to: P2) -> f64 {
        match self.shortest_path(from, to) {
            Some(path) => path.windows(2).map(|w| (w[1] - w[0]).norm()).sum(),
            None => f64::INFINITY,
        }
    }

    /// The shortest-path follower's next low-level action from pose `(p, heading)` toward `goal`:
    /// STOP within `stop_radius_m` (geodesic), else turn toward the next corner of the path when
    /// it is more than half a turn away, else FORWARD.
    pub fn next_action(
        &mut self,
        p: P2,
        heading: f64,
        goal: P2,
        turn_rad: f64,
        stop_radius_m: f64,
    ) -> Action {
        let Some(path) = self.shortest_path(p, goal) else {
            return Action::Stop;
        };
        let len: f64 = path.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        if len < stop_radius_m {
            return Action::Stop;
        }
        // aim at the first corner farther than 5 cm, or the goal
        let target = path
            .iter()
            .skip(1)
            .find(|q| (**q - p).norm() > 0.05)
            .copied()
            .unwrap_or(goal);
        let want = heading_of(target - p);
        let delta = wrap_angle(want - heading);
        if delta.abs() > turn_rad / 2.0 + 1e-9 {
            if delta > 0.0 {
                Action::TurnLeft
            } else {
                Action::TurnRight
            }
        } else {
            Action::Forward
        }
    }

    /// A kinematic FORWARD on the grid (for dense ground truth): sub-steps of a tenth of the step,
    /// sliding along the free axis when blocked. Returns the new position and whether it collided.
    pub fn kinematic_forward(&self, p: P2, heading: f64, step_m: f64) -> (P2, bool) {
        let dir = heading_vector(heading);
        let sub = dir * (step_m / 10.0);
        let mut q = p;
        let mut collided = false;
        for _ in 0..10 {
            let cand = q + sub;
            if self.is_navigable(cand) {
                q = cand;
                continue;
            }
            collided = true;
            let sx = q + P2::new(sub.x, 0.0);
            let sz = q + P2::new(0.0, sub.y);
            if sub.x.abs() >= sub.y.abs() && self.is_navigable(sx) {
                q = sx;
            } else if self.is_navigable(sz) {
                q = sz;
            } else if self.is_navigable(sx) {
                q = sx;
            }
        }
        (q, collided)
    }
}

/// Two-pass 3-4 chamfer distance transform (metres) to the nearest blocked cell.
fn chamfer(free: &[bool], w: usize, h: usize, cell: f32) -> Vec<f32> {
    let big = f32::MAX / 4.0;
    let mut d: Vec<f32> = free.iter().map(|&f| if f { big } else { 0.0 }).collect();
    let (a, b) = (1.0f32, std::f32::consts::SQRT_2);
    for r in 0..h {
        for c in 0..w {
            let i = r * w + c;
            let mut v = d[i];
            if c > 0 {
                v = v.min(d[i - 1] + a);
            }
            if r > 0 {
                v = v.min(d[i - w] + a);
                if c > 0 {
                    v = v.min(d[i - w - 1] + b);
                }
                if c + 1 < w {
                    v = v.min(d[i - w + 1] + b);
                }
            }
            d[i] = v;
        }
    }
    for r in (0..h).rev() {
        for c in (0..w).rev() {
            let i = r * w + c;
            let mut v = d[i];
            if c + 1 < w {
                v = v.min(d[i + 1] + a);
            }
            if r + 1 < h {
                v = v.min(d[i + w] + a);
                if c + 1 < w {
                    v = v.min(d[i + w + 1] + b);
                }
                if c > 0 {
                    v = v.min(d[i + w - 1] + b);
                }
            }
            d[i] = v;
        }
    }
    d.iter().map(|v| v * cell).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An L-shaped corridor, 1 m wide: the horizontal leg x ∈ [0, 5], z ∈ [0, 1]; the vertical leg
    /// x ∈ [4, 5], z ∈ [0, 5]. Obstacles are the complement inside the 5 × 5 square.
    fn l_corridor() -> NavGrid {
        let area = Rect::new(0.0, 0.0, 5.0, 5.0);
        let block = Footprint::Rect {
            rect: Rect::new(-1.0, 1.0, 4.0, 6.0),
        };
        NavGrid::rasterize(area, &[block], 0.05, 0.1, 0.0)
    }

    #[test]
    fn geodesic_on_l_corridor_matches_hand_computation() {
        let mut g = l_corridor();
        // From (0.5, 0.5) to (4.5, 4.5) the taut path wraps the obstacle corner c = (4, 1),
        // inflated into a disc of the agent radius ρ = 0.1: two tangents of length √(d² − ρ²)
        // (d = |a − c| = |b − c| = √(3.5² + 0.5²)) and the arc between the tangent points.
        let a = P2::new(0.5, 0.5);
        let b = P2::new(4.5, 4.5);
        let rho: f64 = 0.1;
        let dd: f64 = (3.5f64 * 3.5 + 0.5 * 0.5).sqrt();
        // the free side spans 360° minus the 106.26° between (a − c) and (b − c)
        let between = ((-3.5f64 * 0.5 + -0.5 * 3.5) / (dd * dd)).acos();
        let arc = std::f64::consts::TAU - between - 2.0 * (rho / dd).acos();
        let expected = 2.0 * (dd * dd - rho * rho).sqrt() + rho * arc; // 7.2026 m
        assert!((expected - 7.2026).abs() < 1e-3, "{expected}");
        let d = g.geodesic_distance(a, b);
        assert!(
            (d - expected).abs() < 0.05,
            "geodesic {d} vs hand-computed {expected}"
        );
        // Euclidean would be shorter
        assert!(d > (b - a).norm() + 0.3);
        // in a straight leg the geodesic is the Euclidean distance
        let s = g.geodesic_distance(P2::new(0.5, 0.5), P2::new(3.5, 0.5));
        assert!((s - 3.0).abs() < 1e-6, "{s}");
        // into the blocked region: unreachable
        assert!(g.geodesic_distance(a, P2::new(2.0, 3.0)).is_infinite());
    }

    #[test]
    fn follower_walks_the_l_corridor() {
        let mut g = l_corridor();
        let goal = P2::new(4.5, 4.5);
        let mut p = P2::new(0.5, 0.5);
        let mut heading = 0.0; // looking along -z: away from the goal
        let turn = 15f64.to_radians();
        for _ in 0..200 {
            match g.next_action(p, heading, goal, turn, 0.25) {
                Action::Stop => break,
                Action::TurnLeft => heading = wrap_angle(heading + turn),
                Action::TurnRight => heading = wrap_angle(heading - turn),
                Action::Forward => p = g.kinematic_forward(p, heading, 0.25).0,
            }
        }
        assert!((p - goal).norm() < 0.3, "ended at {p:?}");
    }

    #[test]
    fn save_load_round_trip() {
        let g = l_corridor();
        let dir = tempfile::tempdir().unwrap();
        g.save(dir.path()).unwrap();
        let h = NavGrid::load(dir.path()).unwrap();
        assert_eq!(g.meta, h.meta);
        assert_eq!(g.free, h.free);
    }

    #[test]
    fn snap_and_clearance() {
        let g = l_corridor();
        assert!(!g.is_navigable(P2::new(2.0, 1.05)));
        let s = g.snap(P2::new(2.0, 1.05), 0.3).unwrap();
        assert!(g.is_navigable(s) && (s.y - 0.875).abs() < 0.06, "{s:?}");
        assert!(g.clearance(P2::new(2.0, 0.5)) > 0.3);
    }

    /// Regression (issue 19): a goal at x = 1e308 overflowed `snap`'s cell arithmetic and
    /// panicked the whole evaluation. Points far off the grid, or not finite, snap to nothing,
    /// are unreachable, and give the follower a STOP.
    #[test]
    fn points_far_off_the_grid_snap_to_nothing_instead_of_overflowing() {
        let mut g = l_corridor();
        let a = P2::new(0.5, 0.5);
        for far in [
            P2::new(1e308, 0.5),
            P2::new(-1e308, 0.5),
            P2::new(0.5, 1e308),
            P2::new(0.5, -1e308),
            P2::new(f64::NAN, 0.5),
            P2::new(f64::INFINITY, f64::NEG_INFINITY),
            P2::new(1e6, 1e6),
        ] {
            assert_eq!(g.snap(far, 0.3), None, "{far:?}");
            assert!(!g.is_navigable(far), "{far:?}");
            assert!(g.geodesic_distance(a, far).is_infinite(), "{far:?}");
            assert!(g.geodesic_distance(far, a).is_infinite(), "{far:?}");
            assert_eq!(g.next_action(a, 0.0, far, 0.26, 0.25), Action::Stop);
        }
        // a huge snap radius is clipped to the grid, not iterated over
        assert!(g.snap(P2::new(2.0, 1.05), 1e300).is_some());
        // just off the edge, within the radius, still snaps onto the grid
        let s = g.snap(P2::new(-0.1, 0.5), 0.3).unwrap();
        assert!(g.is_navigable(s), "{s:?}");
    }

    #[test]
    fn an_episodes_positions_off_the_grid_are_named() {
        let g = l_corridor();
        let text = r#"{"episode_id": 1, "trajectory_id": 1, "scene_id": "s", "start_position": [0.5, 0.0, 0.5], "start_rotation": [0, 0, 0, 1], "info": {"geodesic_distance": 4.0}, "goals": [{"position": [4.5, 0.0, 0.5], "radius": 3.0}], "instruction": {"instruction_text": "go"}, "reference_path": [[0.5, 0.0, 0.5], [4.5, 0.0, 0.5]]}"#;
        let ep: Episode = serde_json::from_str(text).unwrap();
        assert_eq!(g.outside_episode(&ep, 1.0), None);
        let mut far = ep.clone();
        far.goals[0].position[0] = 1e308;
        assert_eq!(
            g.outside_episode(&far, 1.0),
            Some(("goals[0].position".to_string(), [1e308, 0.0, 0.5]))
        );
        let mut far = ep.clone();
        far.reference_path[1][2] = -1e308;
        assert_eq!(
            g.outside_episode(&far, 1.0).map(|f| f.0),
            Some("reference_path[1]".to_string())
        );
        let mut far = ep;
        far.start_position[0] = 7.0; // 2 m past the grid's edge
        assert_eq!(
            g.outside_episode(&far, 1.0).map(|f| f.0),
            Some("start_position".to_string())
        );
    }
}
