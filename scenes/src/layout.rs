//! Procedural house layouts (SPEC §2): a rectangular footprint cut into 3–8 typed rooms by binary
//! space partition (optionally with a hallway strip), doorways on shared walls (a random spanning
//! tree of the room adjacency plus some loops), walls as per-room skins coloured by room kind, and
//! furniture from the catalogue placed against walls, in corners or free-standing, never blocking
//! a doorway. Everything is drawn from one seeded ChaCha stream, so a seed gives one house.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::catalogue::{FurnitureKind, KindLook, Part, Placement, RoomKind, Tint, PALETTE};
use crate::geometry::{r4, Footprint, Rect, P2};

/// Thickness of one room's wall skin; two adjacent rooms give a 0.1 m wall.
pub const SKIN_M: f64 = 0.05;
/// Height of a doorway's opening; a lintel fills the wall above it.
pub const DOOR_HEIGHT_M: f64 = 2.1;
/// Vertical extent of the agent's body (SPEC §1: height 1.5 m), bottom 0.05 m above the floor.
/// Parts overlapping this band are obstacles.
pub const AGENT_Y_RANGE_M: (f64, f64) = (0.05, 1.55);

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Room {
    pub index: usize,
    pub kind: RoomKind,
    pub rect: Rect,
}

/// A doorway between two rooms, on a wall line.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Door {
    pub rooms: [usize; 2],
    /// Centre of the opening `(x, z)` on the wall line.
    pub centre: [f64; 2],
    /// True when the wall runs along x (the line is z = const).
    pub along_x: bool,
    pub width_m: f64,
}

/// One box of wall.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WallPiece {
    pub room: usize,
    pub rect: Rect,
    pub y0: f64,
    pub y1: f64,
}

/// A primitive placed in the house frame, ready for MJCF.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Prim {
    /// Axis-aligned box: centre `(x, y, z)` habitat frame, half-extents `(hx, hy, hz)`.
    Box {
        c: [f64; 3],
        h: [f64; 3],
        rgb: [f32; 3],
    },
    Cylinder {
        c: [f64; 3],
        r: f64,
        hh: f64,
        rgb: [f32; 3],
    },
    Sphere {
        c: [f64; 3],
        r: f64,
        rgb: [f32; 3],
    },
}

impl Prim {
    /// Vertical extent.
    pub fn y_range(&self) -> (f64, f64) {
        match self {
            Prim::Box { c, h, .. } => (c[1] - h[1], c[1] + h[1]),
            Prim::Cylinder { c, hh, .. } => (c[1] - hh, c[1] + hh),
            Prim::Sphere { c, r, .. } => (c[1] - r, c[1] + r),
        }
    }
    /// Footprint on the floor.
    pub fn footprint(&self) -> Footprint {
        match self {
            Prim::Box { c, h, .. } => Footprint::Rect {
                rect: Rect::centred(P2::new(c[0], c[2]), h[0], h[2]),
            },
            Prim::Cylinder { c, r, .. } | Prim::Sphere { c, r, .. } => Footprint::Circle {
                cx: c[0],
                cz: c[2],
                r: *r,
            },
        }
    }
}

/// A piece of furniture in the house.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Furniture {
    pub index: usize,
    pub kind: FurnitureKind,
    pub colour: String,
    pub room: usize,
    /// Centre of the footprint `(x, z)`.
    pub centre: [f64; 2],
    /// Unit vector `(x, z)` from the piece's back to its front.
    pub front: [f64; 2],
    /// Bounding rectangle on the floor.
    pub bounds: Rect,
    pub prims: Vec<Prim>,
}

impl Furniture {
    /// Whether the piece blocks the agent (parts in the agent's height band).
    pub fn obstacle_footprints(&self) -> Vec<Footprint> {
        self.prims
            .iter()
            .filter(|p| {
                let (y0, y1) = p.y_range();
                y1 > AGENT_Y_RANGE_M.0 && y0 < AGENT_Y_RANGE_M.1
            })
            .map(Prim::footprint)
            .collect()
    }
    /// "the red sofa"
    pub fn primary_name(&self) -> &'static str {
        self.kind.names()[0]
    }
}

/// A whole house.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct House {
    pub scene_id: String,
    pub seed: u64,
    pub wall_height_m: f64,
    pub footprint: Rect,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
    pub walls: Vec<WallPiece>,
    pub furniture: Vec<Furniture>,
    /// The house's own floor and wall look per room kind, when it has one (train houses, drawn
    /// by [`House::draw_appearance`]); absent: every kind's canonical look
    /// ([`RoomKind::default_look`]), as in the val_unseen and test houses.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub appearance: Option<Vec<KindLook>>,
}

impl House {
    /// How rooms of `kind` look in this house.
    pub fn look(&self, kind: RoomKind) -> KindLook {
        self.appearance
            .as_ref()
            .and_then(|a| a.iter().find(|l| l.kind == kind))
            .cloned()
            .unwrap_or_else(|| kind.default_look())
    }

    /// Draws the house's own look for every room kind it has, from `rng` alone: one of the kind's
    /// floor materials and wall paints ([`RoomKind::floor_materials`], [`RoomKind::wall_paints`]),
    /// the floor's brightness scaled by 0.88–1.12 and every colour channel moved by up to ±0.03,
    /// so a kind looks different from house to house and stays recognisable. Geometry, furniture
    /// and their colours (which instructions name) are untouched.
    pub fn draw_appearance<R: Rng>(&mut self, rng: &mut R) {
        let mut kinds: Vec<RoomKind> = self.rooms.iter().map(|r| r.kind).collect();
        kinds.sort();
        kinds.dedup();
        let c3 = |v: f32| (v.clamp(0.0, 1.0) * 1000.0).round() / 1000.0;
        let looks = kinds
            .into_iter()
            .map(|kind| {
                let floors = kind.floor_materials();
                let (texture, rgb) = floors[rng.gen_range(0..floors.len())];
                let bright: f32 = rng.gen_range(0.88..1.12);
                let tint: [f32; 3] = std::array::from_fn(|_| rng.gen_range(-0.03..0.03));
                let floor_rgb = rgb.map(|c| std::array::from_fn(|i| c3(c[i] * bright + tint[i])));
                let paints = kind.wall_paints();
                let paint = paints[rng.gen_range(0..paints.len())];
                let wall_rgb = std::array::from_fn(|i| c3(paint[i] + rng.gen_range(-0.03..0.03)));
                KindLook {
                    kind,
                    floor_texture: texture.to_string(),
                    floor_rgb,
                    wall_rgb,
                }
            })
            .collect();
        self.appearance = Some(looks);
    }

    /// All obstacle footprints (walls and blocking furniture parts).
    pub fn obstacles(&self) -> Vec<Footprint> {
        let mut v: Vec<Footprint> = self
            .walls
            .iter()
            .filter(|w| w.y0 < AGENT_Y_RANGE_M.1)
            .map(|w| Footprint::Rect { rect: w.rect })
            .collect();
        for f in &self.furniture {
            v.extend(f.obstacle_footprints());
        }
        v
    }

    /// Index of the room containing `p`, if any.
    pub fn room_at(&self, p: P2) -> Option<usize> {
        self.rooms.iter().position(|r| r.rect.contains(p))
    }

    /// Generates a house from a seed.
    pub fn generate(scene_id: &str, seed: u64) -> House {
        // A layout whose rooms cannot all be joined by doorways is redrawn with the next sub-seed.
        for attempt in 0u64.. {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ attempt.wrapping_mul(0x9E37_79B9_7F4A_7C15));
            if let Some(h) = try_generate(scene_id, seed, &mut rng) {
                return h;
            }
        }
        unreachable!("the attempt loop only ends by returning")
    }
}

fn try_generate(scene_id: &str, seed: u64, rng: &mut ChaCha8Rng) -> Option<House> {
    let n_rooms: usize = rng.gen_range(3..=8);
    let area = n_rooms as f64 * rng.gen_range(12.0..18.0);
    let aspect: f64 = rng.gen_range(1.0..1.6);
    let w = r2((area * aspect).sqrt());
    let d = r2(area / w);
    let footprint = Rect::new(0.0, 0.0, w, d);
    let wall_height_m = r2(rng.gen_range(2.5..3.0));

    // Binary space partition; an optional hallway strip first.
    let mut leaves: Vec<(Rect, bool)> = vec![];
    let mut open: Vec<Rect> = vec![footprint];
    if n_rooms >= 5 && rng.gen_bool(0.4) {
        let hw = r2(rng.gen_range(1.6..2.0));
        let long_x = w >= d;
        let len = if long_x { d } else { w };
        let at = r2(rng.gen_range(0.35..0.65) * len - hw / 2.0);
        let (a, hall, b) = if long_x {
            (
                Rect::new(0.0, 0.0, w, at),
                Rect::new(0.0, at, w, at + hw),
                Rect::new(0.0, at + hw, w, d),
            )
        } else {
            (
                Rect::new(0.0, 0.0, at, d),
                Rect::new(at, 0.0, at + hw, d),
                Rect::new(at + hw, 0.0, w, d),
            )
        };
        if a.width().min(a.depth()) >= 2.6 && b.width().min(b.depth()) >= 2.6 {
            leaves.push((hall, true));
            open = vec![a, b];
        }
    }
    const MIN_SIDE: f64 = 2.6;
    while leaves.len() + open.len() < n_rooms {
        open.sort_by(|a, b| b.area().total_cmp(&a.area()));
        let Some(idx) = open
            .iter()
            .position(|r| r.width().max(r.depth()) >= 2.0 * MIN_SIDE)
        else {
            break;
        };
        let r = open.remove(idx);
        let split_x = r.width() >= r.depth();
        let len = if split_x { r.width() } else { r.depth() };
        let lo = MIN_SIDE / len;
        let f = rng.gen_range(lo.max(0.35)..(1.0 - lo).min(0.65).max(lo.max(0.35) + 1e-6));
        let cut = r2(len * f);
        if split_x {
            open.push(Rect::new(r.x0, r.z0, r.x0 + cut, r.z1));
            open.push(Rect::new(r.x0 + cut, r.z0, r.x1, r.z1));
        } else {
            open.push(Rect::new(r.x0, r.z0, r.x1, r.z0 + cut));
            open.push(Rect::new(r.x0, r.z0 + cut, r.x1, r.z1));
        }
    }
    leaves.extend(open.into_iter().map(|r| (r, false)));
    // A stable order: by position.
    leaves.sort_by(|a, b| a.0.z0.total_cmp(&b.0.z0).then(a.0.x0.total_cmp(&b.0.x0)));

    // Room kinds.
    let mut kinds: Vec<Option<RoomKind>> = leaves
        .iter()
        .map(|(_, hall)| hall.then_some(RoomKind::Hallway))
        .collect();
    let mut order: Vec<usize> = (0..leaves.len()).filter(|&i| kinds[i].is_none()).collect();
    order.sort_by(|&a, &b| leaves[b].0.area().total_cmp(&leaves[a].0.area()));
    if let Some(&big) = order.first() {
        kinds[big] = Some(RoomKind::LivingRoom);
    }
    if order.len() >= 3 {
        kinds[order[order.len() - 1]] = Some(RoomKind::Bathroom);
    }
    let mut pool = vec![
        RoomKind::Kitchen,
        RoomKind::Bedroom,
        RoomKind::Bedroom,
        RoomKind::Office,
        RoomKind::DiningRoom,
        RoomKind::Bedroom,
        RoomKind::Office,
    ];
    pool[1..].shuffle(rng);
    let mut next = pool.into_iter();
    for k in kinds.iter_mut().filter(|k| k.is_none()) {
        *k = Some(next.next().unwrap_or(RoomKind::Bedroom));
    }
    let rooms: Vec<Room> = leaves
        .iter()
        .zip(kinds)
        .enumerate()
        .map(|(index, ((rect, _), kind))| Room {
            index,
            kind: kind.unwrap_or(RoomKind::Bedroom),
            rect: *rect,
        })
        .collect();

    // Adjacency: shared wall intervals long enough for a doorway with margins.
    let mut adj: Vec<(usize, usize, bool, f64, f64, f64)> = vec![];
    for i in 0..rooms.len() {
        for j in i + 1..rooms.len() {
            if let Some((along_x, line, lo, hi)) = shared_wall(&rooms[i].rect, &rooms[j].rect) {
                if hi - lo >= 1.8 {
                    adj.push((i, j, along_x, line, lo, hi));
                }
            }
        }
    }
    adj.shuffle(rng);
    let mut parent: Vec<usize> = (0..rooms.len()).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let mut doors = vec![];
    for &(i, j, along_x, line, lo, hi) in &adj {
        let (a, b) = (find(&mut parent, i), find(&mut parent, j));
        let hallway = rooms[i].kind == RoomKind::Hallway || rooms[j].kind == RoomKind::Hallway;
        let join = a != b || rng.gen_bool(if hallway { 0.7 } else { 0.25 });
        if !join {
            continue;
        }
        parent[a] = b;
        let width = r2(rng.gen_range(0.9..1.2));
        let c = r2(rng.gen_range(lo + width / 2.0 + 0.3..hi - width / 2.0 - 0.3));
        let centre = if along_x { [c, line] } else { [line, c] };
        doors.push(Door {
            rooms: [i, j],
            centre,
            along_x,
            width_m: width,
        });
    }
    let root = find(&mut parent, 0);
    if (0..rooms.len()).any(|i| find(&mut parent, i) != root) {
        return None;
    }

    let walls = build_walls(&rooms, &doors, wall_height_m);
    let mut house = House {
        scene_id: scene_id.to_string(),
        seed,
        wall_height_m,
        footprint,
        rooms,
        doors,
        walls,
        furniture: vec![],
        appearance: None,
    };
    place_furniture(&mut house, rng);
    Some(house)
}

fn r2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// The wall two rectangles share: `(along_x, line coordinate, lo, hi)`.
fn shared_wall(a: &Rect, b: &Rect) -> Option<(bool, f64, f64, f64)> {
    let eps = 1e-6;
    let zs = (a.z0.max(b.z0), a.z1.min(b.z1));
    let xs = (a.x0.max(b.x0), a.x1.min(b.x1));
    if ((a.x1 - b.x0).abs() < eps || (b.x1 - a.x0).abs() < eps) && zs.1 > zs.0 {
        let line = if (a.x1 - b.x0).abs() < eps {
            a.x1
        } else {
            a.x0
        };
        return Some((false, line, zs.0, zs.1));
    }
    if ((a.z1 - b.z0).abs() < eps || (b.z1 - a.z0).abs() < eps) && xs.1 > xs.0 {
        let line = if (a.z1 - b.z0).abs() < eps {
            a.z1
        } else {
            a.z0
        };
        return Some((true, line, xs.0, xs.1));
    }
    None
}

/// Per-room wall skins with doorway openings and lintels.
fn build_walls(rooms: &[Room], doors: &[Door], height: f64) -> Vec<WallPiece> {
    let mut out = vec![];
    for room in rooms {
        let r = room.rect;
        // (along_x, line, lo, hi, inward sign)
        let sides = [
            (true, r.z0, r.x0, r.x1, 1.0),
            (true, r.z1, r.x0, r.x1, -1.0),
            (false, r.x0, r.z0, r.z1, 1.0),
            (false, r.x1, r.z0, r.z1, -1.0),
        ];
        for (along_x, line, lo, hi, inward) in sides {
            let mut gaps: Vec<(f64, f64)> = doors
                .iter()
                .filter(|d| d.rooms.contains(&room.index) && d.along_x == along_x)
                .filter(|d| {
                    let (c_line, c_along) = if along_x {
                        (d.centre[1], d.centre[0])
                    } else {
                        (d.centre[0], d.centre[1])
                    };
                    (c_line - line).abs() < 1e-6 && c_along > lo && c_along < hi
                })
                .map(|d| {
                    let c = if along_x { d.centre[0] } else { d.centre[1] };
                    (c - d.width_m / 2.0, c + d.width_m / 2.0)
                })
                .collect();
            gaps.sort_by(|a, b| a.0.total_cmp(&b.0));
            let skin = |a: f64, b: f64| -> Rect {
                let (l0, l1) = if inward > 0.0 {
                    (line, line + SKIN_M)
                } else {
                    (line - SKIN_M, line)
                };
                if along_x {
                    Rect::new(a, l0, b, l1)
                } else {
                    Rect::new(l0, a, l1, b)
                }
            };
            let mut start = lo;
            for &(g0, g1) in &gaps {
                if g0 > start {
                    out.push(WallPiece {
                        room: room.index,
                        rect: skin(start, g0),
                        y0: 0.0,
                        y1: height,
                    });
                }
                out.push(WallPiece {
                    room: room.index,
                    rect: skin(g0, g1),
                    y0: DOOR_HEIGHT_M,
                    y1: height,
                });
                start = g1;
            }
            if hi > start {
                out.push(WallPiece {
                    room: room.index,
                    rect: skin(start, hi),
                    y0: 0.0,
                    y1: height,
                });
            }
        }
    }
    out
}

/// Keep-out zones in front of doorways, on both sides.
fn door_keepouts(house: &House, room: usize) -> Vec<Rect> {
    house
        .doors
        .iter()
        .filter(|d| d.rooms.contains(&room))
        .map(|d| {
            let c = P2::new(d.centre[0], d.centre[1]);
            let half_along = d.width_m / 2.0 + 0.3;
            if d.along_x {
                Rect::centred(c, half_along, 1.0)
            } else {
                Rect::centred(c, 1.0, half_along)
            }
        })
        .collect()
}

/// Points just inside `room` at each of its doorways.
fn door_inner_points(house: &House, room: usize) -> Vec<P2> {
    let rect = house.rooms[room].rect;
    house
        .doors
        .iter()
        .filter(|d| d.rooms.contains(&room))
        .map(|d| {
            let c = P2::new(d.centre[0], d.centre[1]);
            let toward = rect.centre() - c;
            let n = if d.along_x {
                P2::new(0.0, toward.y.signum())
            } else {
                P2::new(toward.x.signum(), 0.0)
            };
            c + n * 0.35
        })
        .collect()
}

fn place_furniture(house: &mut House, rng: &mut ChaCha8Rng) {
    let mut index = 0;
    for ri in 0..house.rooms.len() {
        let room = house.rooms[ri].clone();
        let inner = room.rect.expand(-SKIN_M);
        let keepouts = door_keepouts(house, ri);
        let door_pts = door_inner_points(house, ri);
        let (required, optional) = room.kind.furniture();
        let mut wanted: Vec<FurnitureKind> = required.to_vec();
        let extra = ((room.rect.area() / 7.0).round() as usize).clamp(1, 4);
        let mut opt = optional.to_vec();
        opt.shuffle(rng);
        wanted.extend(opt.into_iter().take(extra));
        let mut placed: Vec<Furniture> = vec![];
        for kind in wanted {
            for _try in 0..25 {
                let Some(f) = propose(kind, &inner, index, ri, rng) else {
                    break;
                };
                let blocked_door =
                    !kind.walkable() && keepouts.iter().any(|k| k.overlaps(&f.bounds.expand(0.05)));
                let collides = placed.iter().any(|p| {
                    !(p.kind.walkable() || kind.walkable())
                        && p.bounds.expand(0.15).overlaps(&f.bounds)
                });
                let rug_clash = kind.walkable()
                    && placed
                        .iter()
                        .any(|p| p.kind.walkable() && p.bounds.overlaps(&f.bounds));
                if blocked_door || collides || rug_clash {
                    continue;
                }
                let mut trial = placed.clone();
                trial.push(f.clone());
                if !room_connected(&inner, &trial, &door_pts) {
                    continue;
                }
                placed.push(f);
                index += 1;
                break;
            }
        }
        house.furniture.extend(placed);
    }
}

fn propose(
    kind: FurnitureKind,
    inner: &Rect,
    index: usize,
    room: usize,
    rng: &mut ChaCha8Rng,
) -> Option<Furniture> {
    let (w, d) = kind.size();
    let fronts = [
        P2::new(0.0, 1.0),
        P2::new(0.0, -1.0),
        P2::new(1.0, 0.0),
        P2::new(-1.0, 0.0),
    ];
    let front = fronts[rng.gen_range(0..4)];
    // extents along x and z once rotated
    let (ex, ez) = if front.x == 0.0 { (w, d) } else { (d, w) };
    if ex + 0.1 > inner.width() || ez + 0.1 > inner.depth() {
        return None;
    }
    let gap = 0.03;
    let centre = match kind.placement() {
        Placement::Wall => {
            // back against the wall behind `front`
            let along_x = front.x == 0.0;
            if along_x {
                let x = rng.gen_range(inner.x0 + ex / 2.0 + gap..inner.x1 - ex / 2.0 - gap);
                let z = if front.y > 0.0 {
                    inner.z0 + ez / 2.0 + gap
                } else {
                    inner.z1 - ez / 2.0 - gap
                };
                P2::new(x, z)
            } else {
                let z = rng.gen_range(inner.z0 + ez / 2.0 + gap..inner.z1 - ez / 2.0 - gap);
                let x = if front.x > 0.0 {
                    inner.x0 + ex / 2.0 + gap
                } else {
                    inner.x1 - ex / 2.0 - gap
                };
                P2::new(x, z)
            }
        }
        Placement::Corner => {
            let cx = if rng.gen_bool(0.5) {
                inner.x0 + ex / 2.0 + 0.08
            } else {
                inner.x1 - ex / 2.0 - 0.08
            };
            let cz = if rng.gen_bool(0.5) {
                inner.z0 + ez / 2.0 + 0.08
            } else {
                inner.z1 - ez / 2.0 - 0.08
            };
            P2::new(cx, cz)
        }
        Placement::Centre => {
            let c = inner.centre();
            let jx = (inner.width() - ex).max(0.0) / 2.0 * 0.4;
            let jz = (inner.depth() - ez).max(0.0) / 2.0 * 0.4;
            P2::new(c.x + rng.gen_range(-jx..=jx), c.y + rng.gen_range(-jz..=jz))
        }
    };
    let centre = P2::new(r4(centre.x), r4(centre.y));
    let colour = PALETTE[rng.gen_range(0..PALETTE.len())];
    let right = P2::new(front.y, -front.x);
    let to_world = |u: f64, v: f64| centre + right * u + front * v;
    let rgb_of = |t: Tint| match t {
        Tint::Main => colour.1,
        Tint::Fixed(c) => c.map(|v| v as f32 / 255.0),
    };
    let prims = kind
        .parts()
        .into_iter()
        .map(|p| match p {
            Part::Box { c, h, tint } => {
                let wc = to_world(c[0], c[2]);
                let (hx, hz) = if front.x == 0.0 {
                    (h[0], h[2])
                } else {
                    (h[2], h[0])
                };
                Prim::Box {
                    c: [r4(wc.x), r4(c[1]), r4(wc.y)],
                    h: [r4(hx), r4(h[1]), r4(hz)],
                    rgb: rgb_of(tint),
                }
            }
            Part::Cyl { c, r, hh, tint } => {
                let wc = to_world(c[0], c[2]);
                Prim::Cylinder {
                    c: [r4(wc.x), r4(c[1]), r4(wc.y)],
                    r,
                    hh,
                    rgb: rgb_of(tint),
                }
            }
            Part::Ball { c, r, tint } => {
                let wc = to_world(c[0], c[2]);
                Prim::Sphere {
                    c: [r4(wc.x), r4(c[1]), r4(wc.y)],
                    r,
                    rgb: rgb_of(tint),
                }
            }
        })
        .collect();
    Some(Furniture {
        index,
        kind,
        colour: colour.0.to_string(),
        room,
        centre: [centre.x, centre.y],
        front: [front.x, front.y],
        bounds: Rect::centred(centre, ex / 2.0, ez / 2.0),
        prims,
    })
}

/// Whether, inside one room, every doorway can still reach every other and most of the floor
/// (a coarse 0.1 m flood fill with the agent radius plus a margin).
fn room_connected(inner: &Rect, furniture: &[Furniture], door_pts: &[P2]) -> bool {
    let cell = 0.1;
    let clear = 0.15;
    let nx = (inner.width() / cell).floor() as usize;
    let nz = (inner.depth() / cell).floor() as usize;
    let obstacles: Vec<Footprint> = furniture
        .iter()
        .flat_map(|f| f.obstacle_footprints())
        .collect();
    let centre = |i: usize, j: usize| {
        P2::new(
            inner.x0 + (i as f64 + 0.5) * cell,
            inner.z0 + (j as f64 + 0.5) * cell,
        )
    };
    let mut free = vec![false; nx * nz];
    for j in 0..nz {
        for i in 0..nx {
            let p = centre(i, j);
            let wall = p.x - inner.x0 < clear
                || inner.x1 - p.x < clear
                || p.y - inner.z0 < clear
                || inner.z1 - p.y < clear;
            free[j * nx + i] = !wall && obstacles.iter().all(|o| o.distance(p) >= clear);
        }
    }
    let total = free.iter().filter(|f| **f).count();
    let cell_of = |p: P2| {
        let i = (((p.x - inner.x0) / cell).floor() as isize).clamp(0, nx as isize - 1) as usize;
        let j = (((p.y - inner.z0) / cell).floor() as isize).clamp(0, nz as isize - 1) as usize;
        (i, j)
    };
    let seeds: Vec<(usize, usize)> = if door_pts.is_empty() {
        vec![cell_of(inner.centre())]
    } else {
        door_pts.iter().map(|&p| cell_of(p)).collect()
    };
    let (si, sj) = seeds[0];
    if !free[sj * nx + si] {
        return false;
    }
    let mut seen = vec![false; nx * nz];
    let mut stack = vec![(si, sj)];
    seen[sj * nx + si] = true;
    let mut count = 0;
    while let Some((i, j)) = stack.pop() {
        count += 1;
        let nb = [
            (i.wrapping_sub(1), j),
            (i + 1, j),
            (i, j.wrapping_sub(1)),
            (i, j + 1),
        ];
        for (a, b) in nb {
            if a < nx && b < nz && free[b * nx + a] && !seen[b * nx + a] {
                seen[b * nx + a] = true;
                stack.push((a, b));
            }
        }
    }
    seeds.iter().all(|&(i, j)| seen[j * nx + i]) && count * 10 >= total * 6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_drawn_look_varies_by_house_within_the_kind_and_is_reproducible() {
        use crate::mjcf::house_mjcf;
        let plain = House::generate("h", 3);
        assert!(plain.appearance.is_none());
        for r in &plain.rooms {
            assert_eq!(plain.look(r.kind), r.kind.default_look());
        }
        let draw = |salt: u64| {
            let mut h = plain.clone();
            h.draw_appearance(&mut ChaCha8Rng::seed_from_u64(salt));
            h
        };
        let (a, b, c) = (draw(1), draw(1), draw(2));
        assert_eq!(a.appearance, b.appearance);
        assert_eq!(house_mjcf(&a), house_mjcf(&b));
        assert_ne!(a.appearance, c.appearance);
        assert_ne!(house_mjcf(&a), house_mjcf(&plain));
        for r in &a.rooms {
            let look = a.look(r.kind);
            // one of the kind's materials, its colours moved by at most ±12% and ±0.03
            let floors = r.kind.floor_materials();
            assert!(floors.iter().any(|(tex, rgb)| {
                *tex == look.floor_texture
                    && (0..2).all(|k| {
                        (0..3).all(|i| {
                            let (v, c) = (look.floor_rgb[k][i], rgb[k][i]);
                            v >= (c * 0.88 - 0.031).max(0.0) && v <= (c * 1.12 + 0.031).min(1.0)
                        })
                    })
            }));
            assert!(r
                .kind
                .wall_paints()
                .iter()
                .any(|p| { (0..3).all(|i| (look.wall_rgb[i] - p[i]).abs() <= 0.031) }));
        }
        // serialised only when present: a house without its own look keeps version 1's JSON
        let json = serde_json::to_string(&plain).unwrap();
        assert!(!json.contains("appearance"));
        let back: House = serde_json::from_str(&serde_json::to_string(&a).unwrap()).unwrap();
        assert_eq!(back.appearance, a.appearance);
    }

    #[test]
    fn houses_are_deterministic_and_valid() {
        for seed in 0..30 {
            let a = House::generate("h", seed);
            let b = House::generate("h", seed);
            assert_eq!(
                serde_json::to_string(&a).unwrap(),
                serde_json::to_string(&b).unwrap()
            );
            assert!(
                (3..=8).contains(&a.rooms.len()),
                "seed {seed}: {} rooms",
                a.rooms.len()
            );
            assert!(a.doors.len() >= a.rooms.len() - 1);
            assert!(a.wall_height_m >= 2.5 && a.wall_height_m <= 3.0);
            for d in &a.doors {
                assert!(d.width_m >= 0.9 && d.width_m <= 1.2);
            }
            // every room has its required furniture or at least something
            assert!(!a.furniture.is_empty());
        }
    }
}
