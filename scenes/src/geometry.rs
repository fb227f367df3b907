//! Plane geometry on the floor of the habitat frame: a point `(x, z)` stands for habitat
//! `(x, 0, z)`. Headings follow habitat: θ = 0 looks along −z, positive θ turns counter-clockwise
//! seen from above (+y), so the forward vector of θ is `(−sin θ, −cos θ)`.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

/// A point or vector on the floor plane, `(x, z)` in metres.
pub type P2 = Vector2<f64>;

/// Forward unit vector `(x, z)` of a habitat heading in radians.
pub fn heading_vector(heading: f64) -> P2 {
    P2::new(-heading.sin(), -heading.cos())
}

/// Habitat heading (radians, in (−π, π]) of a direction `(x, z)`.
pub fn heading_of(dir: P2) -> f64 {
    (-dir.x).atan2(-dir.y)
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r -= t;
    }
    r
}

/// Habitat quaternion `[x, y, z, w]` of a pure heading about +y.
pub fn heading_to_quat(heading: f64) -> [f64; 4] {
    let h = heading / 2.0;
    [0.0, h.sin(), 0.0, h.cos()]
}

/// Heading of a habitat quaternion `[x, y, z, w]`, or `None` when it is not a rotation about the
/// vertical axis (non-yaw components above 1e-3 after normalisation).
pub fn quat_to_heading(q: [f64; 4]) -> Option<f64> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n.is_nan() || n <= 1e-9 {
        return None;
    }
    let [x, y, z, w] = q.map(|v| v / n);
    if x.abs() > 1e-3 || z.abs() > 1e-3 {
        return None;
    }
    Some(wrap_angle(2.0 * y.atan2(w)))
}

/// An axis-aligned rectangle on the floor, `[x0, x1] × [z0, z1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    pub x0: f64,
    pub z0: f64,
    pub x1: f64,
    pub z1: f64,
}

impl Rect {
    pub fn new(x0: f64, z0: f64, x1: f64, z1: f64) -> Self {
        Rect {
            x0: x0.min(x1),
            z0: z0.min(z1),
            x1: x0.max(x1),
            z1: z0.max(z1),
        }
    }
    pub fn centred(c: P2, half_x: f64, half_z: f64) -> Self {
        Rect::new(c.x - half_x, c.y - half_z, c.x + half_x, c.y + half_z)
    }
    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }
    pub fn depth(&self) -> f64 {
        self.z1 - self.z0
    }
    pub fn area(&self) -> f64 {
        self.width() * self.depth()
    }
    pub fn centre(&self) -> P2 {
        P2::new((self.x0 + self.x1) / 2.0, (self.z0 + self.z1) / 2.0)
    }
    pub fn contains(&self, p: P2) -> bool {
        p.x >= self.x0 && p.x <= self.x1 && p.y >= self.z0 && p.y <= self.z1
    }
    pub fn expand(&self, m: f64) -> Rect {
        Rect::new(self.x0 - m, self.z0 - m, self.x1 + m, self.z1 + m)
    }
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.z0 < o.z1 && o.z0 < self.z1
    }
    /// Euclidean distance from `p` to the rectangle (0 inside).
    pub fn distance(&self, p: P2) -> f64 {
        let dx = (self.x0 - p.x).max(0.0).max(p.x - self.x1);
        let dz = (self.z0 - p.y).max(0.0).max(p.y - self.z1);
        (dx * dx + dz * dz).sqrt()
    }
}

/// The footprint of an obstacle on the floor plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Footprint {
    Rect { rect: Rect },
    Circle { cx: f64, cz: f64, r: f64 },
}

impl Footprint {
    /// Distance from `p` to the footprint (0 inside).
    pub fn distance(&self, p: P2) -> f64 {
        match self {
            Footprint::Rect { rect } => rect.distance(p),
            Footprint::Circle { cx, cz, r } => ((p - P2::new(*cx, *cz)).norm() - r).max(0.0),
        }
    }
    /// Bounding rectangle.
    pub fn bounds(&self) -> Rect {
        match self {
            Footprint::Rect { rect } => *rect,
            Footprint::Circle { cx, cz, r } => Rect::centred(P2::new(*cx, *cz), *r, *r),
        }
    }
}

/// Rounds to 4 decimals (0.1 mm) so that written files are short and stable.
pub fn r4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_conventions() {
        let f = heading_vector(0.0);
        assert!((f - P2::new(0.0, -1.0)).norm() < 1e-12);
        // a quarter turn to the left (counter-clockwise from above) looks along −x
        let l = heading_vector(std::f64::consts::FRAC_PI_2);
        assert!((l - P2::new(-1.0, 0.0)).norm() < 1e-12);
        for k in -12..12 {
            let h = wrap_angle(k as f64 * 0.3);
            assert!((heading_of(heading_vector(h)) - h).abs() < 1e-9);
            assert!((quat_to_heading(heading_to_quat(h)).unwrap() - h).abs() < 1e-9);
        }
        assert!(quat_to_heading([0.3, 0.0, 0.0, 0.95]).is_none());
    }

    #[test]
    fn rect_distance() {
        let r = Rect::new(0.0, 0.0, 2.0, 1.0);
        assert_eq!(r.distance(P2::new(1.0, 0.5)), 0.0);
        assert!((r.distance(P2::new(3.0, 2.0)) - 2f64.sqrt()).abs() < 1e-12);
    }
}
