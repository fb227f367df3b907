//! The agent's frame: habitat world coordinates (x right, y up, z back; heading about +y, 0
//! facing −z) to and from the egocentric `(fwd, left)` metres that the grid map, the waypoint
//! candidates and Node2Cell use.

/// Ego coordinates `(fwd, left)` of habitat point `q` seen from `origin` at habitat `heading`.
pub fn world_to_ego(origin: [f64; 3], heading: f64, q: [f64; 3]) -> (f64, f64) {
    let (dx, dz) = (q[0] - origin[0], q[2] - origin[2]);
    let (s, c) = heading.sin_cos();
    (-dx * s - dz * c, -dx * c + dz * s)
}

/// The habitat point at ego `(fwd, left)` from `origin` at `heading`, at the origin's height.
pub fn ego_to_world(origin: [f64; 3], heading: f64, fwd: f64, left: f64) -> [f64; 3] {
    let (s, c) = heading.sin_cos();
    [
        origin[0] - fwd * s - left * c,
        origin[1],
        origin[2] - fwd * c + left * s,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ego_and_world_are_inverse_and_heading_zero_faces_minus_z() {
        let o = [1.0, 0.5, -2.0];
        // heading 0 looks along −z, left is −x
        let (f, l) = world_to_ego(o, 0.0, [1.0, 0.0, -5.0]);
        assert!((f - 3.0).abs() < 1e-12 && l.abs() < 1e-12);
        assert_eq!(ego_to_world(o, 0.0, 1.0, 0.0), [1.0, 0.5, -3.0]);
        assert_eq!(ego_to_world(o, 0.0, 0.0, 1.0), [0.0, 0.5, -2.0]);
        for h in [0.0, 0.7, -2.4, 3.1] {
            let q = ego_to_world(o, h, 2.5, -1.25);
            let (f, l) = world_to_ego(o, h, q);
            assert!((f - 2.5).abs() < 1e-12 && (l + 1.25).abs() < 1e-12, "{h}");
        }
    }
}
