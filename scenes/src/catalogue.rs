//! The fixed vocabularies of the procedural houses: room kinds with their colour families, the
//! colour palette that instructions name ("the red sofa"), and the furniture catalogue. Every
//! piece of furniture is built from MuJoCo primitives (boxes, cylinders, spheres).

use serde::{Deserialize, Serialize};

/// A fieldless enum with `ALL`, its variants in declaration order (so the list cannot miss one).
macro_rules! kinds {
    ($(#[$meta:meta])* pub enum $name:ident { $($variant:ident),* $(,)? }) => {
        $(#[$meta])*
        pub enum $name {
            $($variant),*
        }

        impl $name {
            /// Every kind, in declaration order.
            pub const ALL: &'static [$name] = &[$($name::$variant),*];
        }
    };
}

kinds! {
    /// Kinds of room (SPEC §2).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
    #[serde(rename_all = "snake_case")]
    pub enum RoomKind {
        LivingRoom,
        Kitchen,
        Bedroom,
        Bathroom,
        DiningRoom,
        Office,
        Hallway,
    }
}

impl RoomKind {
    /// The words instructions use for the room.
    pub fn names(self) -> &'static [&'static str] {
        match self {
            RoomKind::LivingRoom => &["living room", "lounge", "sitting room"],
            RoomKind::Kitchen => &["kitchen"],
            RoomKind::Bedroom => &["bedroom"],
            RoomKind::Bathroom => &["bathroom", "washroom"],
            RoomKind::DiningRoom => &["dining room"],
            RoomKind::Office => &["office", "study"],
            RoomKind::Hallway => &["hallway", "corridor", "hall"],
        }
    }

    /// Floor colour family (linear RGB pairs for a checker/noise texture).
    pub fn floor_colours(self) -> [[f32; 3]; 2] {
        match self {
            RoomKind::LivingRoom => [[0.55, 0.38, 0.22], [0.48, 0.32, 0.18]],
            RoomKind::Kitchen => [[0.85, 0.85, 0.82], [0.25, 0.25, 0.28]],
            RoomKind::Bedroom => [[0.62, 0.50, 0.40], [0.58, 0.46, 0.36]],
            RoomKind::Bathroom => [[0.80, 0.90, 0.95], [0.60, 0.75, 0.85]],
            RoomKind::DiningRoom => [[0.45, 0.28, 0.16], [0.40, 0.24, 0.13]],
            RoomKind::Office => [[0.35, 0.37, 0.42], [0.30, 0.32, 0.37]],
            RoomKind::Hallway => [[0.70, 0.66, 0.58], [0.62, 0.58, 0.50]],
        }
    }

    /// Wall colour family.
    pub fn wall_colour(self) -> [f32; 3] {
        match self {
            RoomKind::LivingRoom => [0.93, 0.88, 0.78],
            RoomKind::Kitchen => [0.95, 0.95, 0.90],
            RoomKind::Bedroom => [0.78, 0.84, 0.92],
            RoomKind::Bathroom => [0.88, 0.96, 0.96],
            RoomKind::DiningRoom => [0.92, 0.80, 0.70],
            RoomKind::Office => [0.85, 0.90, 0.80],
            RoomKind::Hallway => [0.90, 0.90, 0.88],
        }
    }

    /// Floor texture builtin (MuJoCo `builtin` attribute) of the kind.
    pub fn floor_texture(self) -> &'static str {
        match self {
            RoomKind::Kitchen | RoomKind::Bathroom => "checker",
            _ => "gradient",
        }
    }

    /// The kind's canonical look: its floor and wall as the val_unseen / test houses (and every
    /// house generated without per-house appearance) show them.
    pub fn default_look(self) -> KindLook {
        KindLook {
            kind: self,
            floor_texture: self.floor_texture().to_string(),
            floor_rgb: self.floor_colours(),
            wall_rgb: self.wall_colour(),
        }
    }

    /// The kind's plausible floor materials: `(MuJoCo builtin, two linear RGB colours)`. The
    /// canonical one ([`RoomKind::default_look`]) is first; a house with its own appearance draws
    /// one of them per kind and jitters its colours.
    pub fn floor_materials(self) -> &'static [(&'static str, [[f32; 3]; 2])] {
        match self {
            // wood of several shades, a beige carpet, a grey carpet
            RoomKind::LivingRoom => &[
                ("gradient", [[0.55, 0.38, 0.22], [0.48, 0.32, 0.18]]),
                ("gradient", [[0.68, 0.52, 0.34], [0.62, 0.46, 0.29]]),
                ("gradient", [[0.40, 0.26, 0.15], [0.35, 0.22, 0.12]]),
                ("flat", [[0.72, 0.66, 0.55], [0.66, 0.60, 0.50]]),
                ("flat", [[0.50, 0.50, 0.50], [0.45, 0.45, 0.46]]),
            ],
            // light and dark tiles, a terracotta tile, stone
            RoomKind::Kitchen => &[
                ("checker", [[0.85, 0.85, 0.82], [0.25, 0.25, 0.28]]),
                ("checker", [[0.90, 0.88, 0.80], [0.70, 0.66, 0.58]]),
                ("checker", [[0.70, 0.40, 0.28], [0.62, 0.34, 0.24]]),
                ("flat", [[0.60, 0.60, 0.58], [0.52, 0.52, 0.50]]),
            ],
            // light wood, carpets
            RoomKind::Bedroom => &[
                ("gradient", [[0.62, 0.50, 0.40], [0.58, 0.46, 0.36]]),
                ("gradient", [[0.75, 0.62, 0.45], [0.70, 0.57, 0.40]]),
                ("flat", [[0.55, 0.58, 0.66], [0.50, 0.53, 0.60]]),
                ("flat", [[0.78, 0.72, 0.64], [0.72, 0.66, 0.58]]),
            ],
            // light tiles: white and blue, white and grey, mint, pale grey-blue (no dark and
            // light checker: that is the kitchen's canonical floor)
            RoomKind::Bathroom => &[
                ("checker", [[0.80, 0.90, 0.95], [0.60, 0.75, 0.85]]),
                ("checker", [[0.92, 0.92, 0.92], [0.62, 0.62, 0.64]]),
                ("checker", [[0.78, 0.92, 0.84], [0.60, 0.80, 0.70]]),
                ("checker", [[0.85, 0.88, 0.92], [0.70, 0.76, 0.84]]),
            ],
            // dark and medium wood, stone
            RoomKind::DiningRoom => &[
                ("gradient", [[0.45, 0.28, 0.16], [0.40, 0.24, 0.13]]),
                ("gradient", [[0.58, 0.40, 0.24], [0.52, 0.35, 0.20]]),
                ("gradient", [[0.32, 0.20, 0.12], [0.28, 0.17, 0.10]]),
                ("checker", [[0.66, 0.60, 0.52], [0.58, 0.52, 0.45]]),
            ],
            // office carpets, wood
            RoomKind::Office => &[
                ("gradient", [[0.35, 0.37, 0.42], [0.30, 0.32, 0.37]]),
                ("flat", [[0.30, 0.34, 0.45], [0.26, 0.30, 0.40]]),
                ("flat", [[0.42, 0.42, 0.40], [0.38, 0.38, 0.36]]),
                ("gradient", [[0.55, 0.40, 0.26], [0.50, 0.35, 0.22]]),
            ],
            // stone, tiles, wood
            RoomKind::Hallway => &[
                ("gradient", [[0.70, 0.66, 0.58], [0.62, 0.58, 0.50]]),
                ("checker", [[0.75, 0.72, 0.66], [0.55, 0.52, 0.48]]),
                ("gradient", [[0.58, 0.44, 0.30], [0.52, 0.39, 0.26]]),
                ("flat", [[0.62, 0.62, 0.60], [0.56, 0.56, 0.54]]),
            ],
        }
    }

    /// The kind's plausible wall paints (linear RGB), the canonical one first.
    pub fn wall_paints(self) -> &'static [[f32; 3]] {
        match self {
            RoomKind::LivingRoom => &[
                [0.93, 0.88, 0.78],
                [0.95, 0.93, 0.88],
                [0.86, 0.80, 0.68],
                [0.84, 0.86, 0.78],
            ],
            RoomKind::Kitchen => &[
                [0.95, 0.95, 0.90],
                [0.96, 0.92, 0.76],
                [0.90, 0.94, 0.92],
                [0.98, 0.98, 0.98],
            ],
            RoomKind::Bedroom => &[
                [0.78, 0.84, 0.92],
                [0.86, 0.80, 0.90],
                [0.94, 0.90, 0.84],
                [0.80, 0.88, 0.84],
            ],
            RoomKind::Bathroom => &[
                [0.88, 0.96, 0.96],
                [0.96, 0.96, 0.96],
                [0.84, 0.90, 0.96],
                [0.90, 0.96, 0.88],
            ],
            RoomKind::DiningRoom => &[
                [0.92, 0.80, 0.70],
                [0.86, 0.72, 0.62],
                [0.94, 0.90, 0.80],
                [0.82, 0.84, 0.74],
            ],
            RoomKind::Office => &[
                [0.85, 0.90, 0.80],
                [0.88, 0.88, 0.86],
                [0.80, 0.84, 0.90],
                [0.92, 0.88, 0.80],
            ],
            RoomKind::Hallway => &[
                [0.90, 0.90, 0.88],
                [0.94, 0.91, 0.84],
                [0.84, 0.84, 0.84],
                [0.90, 0.86, 0.80],
            ],
        }
    }

    /// Furniture that must be in a room of this kind, then optional furniture.
    pub fn furniture(self) -> (&'static [FurnitureKind], &'static [FurnitureKind]) {
        use FurnitureKind::*;
        match self {
            RoomKind::LivingRoom => (
                &[Sofa, Tv],
                &[Armchair, CoffeeTable, Plant, Lamp, Shelf, Rug],
            ),
            RoomKind::Kitchen => (&[Counter, Fridge], &[Stove, Table, Chair, Plant]),
            RoomKind::Bedroom => (&[Bed], &[Nightstand, Wardrobe, Desk, Lamp, Plant, Rug]),
            RoomKind::Bathroom => (&[Toilet, Sink], &[Bathtub, Shelf, Plant]),
            RoomKind::DiningRoom => (&[DiningTable], &[Cabinet, Plant, Lamp, Chair]),
            RoomKind::Office => (&[Desk, Bookshelf], &[Chair, Plant, Lamp, Armchair]),
            RoomKind::Hallway => (&[], &[Plant, Console, Lamp, Bench]),
        }
    }
}

/// How the rooms of one kind look in one house: the floor's texture builtin and two colours, the
/// wall paint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KindLook {
    pub kind: RoomKind,
    /// MuJoCo `builtin` of the floor texture (`gradient`, `checker`, `flat`).
    pub floor_texture: String,
    /// Linear RGB.
    pub floor_rgb: [[f32; 3]; 2],
    /// Linear RGB.
    pub wall_rgb: [f32; 3],
}

/// The colour palette: names instructions use, with linear RGB.
pub const PALETTE: &[(&str, [f32; 3])] = &[
    ("red", [0.78, 0.10, 0.10]),
    ("blue", [0.12, 0.25, 0.75]),
    ("green", [0.15, 0.55, 0.20]),
    ("yellow", [0.92, 0.80, 0.15]),
    ("white", [0.95, 0.95, 0.95]),
    ("black", [0.08, 0.08, 0.08]),
    ("gray", [0.50, 0.50, 0.52]),
    ("brown", [0.45, 0.28, 0.12]),
    ("orange", [0.92, 0.45, 0.10]),
    ("purple", [0.45, 0.18, 0.60]),
    ("pink", [0.92, 0.55, 0.65]),
];

/// Looks a palette colour up by name.
pub fn palette_rgb(name: &str) -> Option<[f32; 3]> {
    PALETTE.iter().find(|(n, _)| *n == name).map(|(_, c)| *c)
}

/// How a piece is placed in its room.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// Back against a wall.
    Wall,
    /// Free-standing, away from the walls.
    Centre,
    /// In a corner.
    Corner,
}

kinds! {
    /// Kinds of furniture in the catalogue.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
    #[serde(rename_all = "snake_case")]
    pub enum FurnitureKind {
        Bed,
        Nightstand,
        Wardrobe,
        Desk,
        Chair,
        Sofa,
        Armchair,
        CoffeeTable,
        Tv,
        Table,
        DiningTable,
        Cabinet,
        Fridge,
        Counter,
        Stove,
        Toilet,
        Sink,
        Bathtub,
        Shelf,
        Bookshelf,
        Plant,
        Lamp,
        Console,
        Bench,
        Rug,
    }
}

/// A primitive of a piece of furniture, in the piece's local frame: `u` across its width, `v`
/// from its back (−) to its front (+), `y` up from the floor; all in metres.
#[derive(Debug, Clone, Copy)]
pub enum Part {
    /// Box with centre `(u, y, v)` and half-extents `(hu, hy, hv)`.
    Box {
        c: [f64; 3],
        h: [f64; 3],
        tint: Tint,
    },
    /// Vertical cylinder, centre `(u, y, v)`, radius, half-height.
    Cyl {
        c: [f64; 3],
        r: f64,
        hh: f64,
        tint: Tint,
    },
    /// Sphere, centre `(u, y, v)`, radius.
    Ball { c: [f64; 3], r: f64, tint: Tint },
}

/// Which colour a part takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tint {
    /// The piece's named colour.
    Main,
    /// A fixed secondary colour (linear RGB).
    Fixed([u8; 3]),
}

const WOOD: Tint = Tint::Fixed([110, 72, 40]);
const LINEN: Tint = Tint::Fixed([235, 232, 225]);
const DARK: Tint = Tint::Fixed([25, 25, 28]);
const STEEL: Tint = Tint::Fixed([170, 172, 178]);
const LEAF: Tint = Tint::Fixed([40, 120, 45]);
const PORCELAIN: Tint = Tint::Fixed([245, 245, 248]);

fn bx(c: [f64; 3], h: [f64; 3], tint: Tint) -> Part {
    Part::Box { c, h, tint }
}

fn legs(w: f64, d: f64, top_y: f64, r: f64, tint: Tint) -> Vec<Part> {
    let (u, v) = (w / 2.0 - r - 0.02, d / 2.0 - r - 0.02);
    [(-u, -v), (u, -v), (-u, v), (u, v)]
        .iter()
        .map(|&(a, b)| Part::Cyl {
            c: [a, top_y / 2.0, b],
            r,
            hh: top_y / 2.0,
            tint,
        })
        .collect()
}

impl FurnitureKind {
    /// The words instructions use for it.
    pub fn names(self) -> &'static [&'static str] {
        use FurnitureKind::*;
        match self {
            Bed => &["bed"],
            Nightstand => &["nightstand", "bedside table"],
            Wardrobe => &["wardrobe", "closet"],
            Desk => &["desk"],
            Chair => &["chair"],
            Sofa => &["sofa", "couch"],
            Armchair => &["armchair"],
            CoffeeTable => &["coffee table"],
            Tv => &["tv", "television"],
            Table => &["table"],
            DiningTable => &["dining table", "table"],
            Cabinet => &["cabinet", "sideboard"],
            Fridge => &["fridge", "refrigerator"],
            Counter => &["counter"],
            Stove => &["stove", "oven"],
            Toilet => &["toilet"],
            Sink => &["sink"],
            Bathtub => &["bathtub", "tub"],
            Shelf => &["shelf"],
            Bookshelf => &["bookshelf", "bookcase"],
            Plant => &["plant", "potted plant"],
            Lamp => &["lamp", "floor lamp"],
            Console => &["console table", "side table"],
            Bench => &["bench"],
            Rug => &["rug", "carpet"],
        }
    }

    /// Placement rule.
    pub fn placement(self) -> Placement {
        use FurnitureKind::*;
        match self {
            CoffeeTable | Table | DiningTable | Rug => Placement::Centre,
            Plant | Lamp => Placement::Corner,
            _ => Placement::Wall,
        }
    }

    /// Footprint size `(width along u, depth along v)` in metres.
    pub fn size(self) -> (f64, f64) {
        use FurnitureKind::*;
        match self {
            Bed => (1.6, 2.0),
            Nightstand => (0.45, 0.45),
            Wardrobe => (1.2, 0.6),
            Desk => (1.3, 0.65),
            Chair => (0.5, 0.5),
            Sofa => (2.0, 0.9),
            Armchair => (0.85, 0.85),
            CoffeeTable => (1.0, 0.6),
            Tv => (1.4, 0.45),
            Table => (1.2, 0.8),
            DiningTable => (1.6, 0.9),
            Cabinet => (1.2, 0.5),
            Fridge => (0.8, 0.7),
            Counter => (2.0, 0.6),
            Stove => (0.6, 0.6),
            Toilet => (0.42, 0.7),
            Sink => (0.6, 0.45),
            Bathtub => (1.7, 0.75),
            Shelf => (1.0, 0.35),
            Bookshelf => (1.0, 0.35),
            Plant => (0.5, 0.5),
            Lamp => (0.4, 0.4),
            Console => (1.0, 0.35),
            Bench => (1.2, 0.4),
            Rug => (1.8, 1.2),
        }
    }

    /// Whether the agent can walk over it (only the rug).
    pub fn walkable(self) -> bool {
        matches!(self, FurnitureKind::Rug)
    }

    /// The primitives that make the piece, in its local frame.
    pub fn parts(self) -> Vec<Part> {
        use FurnitureKind::*;
        let (w, d) = self.size();
        let (hw, hd) = (w / 2.0, d / 2.0);
        match self {
            Bed => vec![
                bx([0.0, 0.2, 0.0], [hw, 0.2, hd], Tint::Main),
                bx([0.0, 0.47, 0.05], [hw - 0.03, 0.07, hd - 0.08], LINEN),
                bx([0.0, 0.6, -hd + 0.05], [hw, 0.6, 0.05], WOOD),
                bx([0.0, 0.58, -hd + 0.3], [hw - 0.25, 0.05, 0.15], LINEN),
            ],
            Nightstand | Cabinet | Console => {
                let top = match self {
                    Nightstand => 0.55,
                    Cabinet => 1.0,
                    _ => 0.85,
                };
                vec![bx([0.0, top / 2.0, 0.0], [hw, top / 2.0, hd], Tint::Main)]
            }
            Wardrobe => vec![
                bx([0.0, 1.0, 0.0], [hw, 1.0, hd], Tint::Main),
                bx([0.0, 1.0, hd], [0.01, 0.9, 0.01], DARK),
            ],
            Desk | Table | DiningTable | CoffeeTable => {
                let top = if self == CoffeeTable { 0.45 } else { 0.75 };
                let mut p = legs(w, d, top - 0.04, 0.03, WOOD);
                p.push(bx([0.0, top - 0.02, 0.0], [hw, 0.02, hd], Tint::Main));
                p
            }
            Chair | Bench => {
                let mut p = legs(w, d, 0.43, 0.02, WOOD);
                p.push(bx([0.0, 0.45, 0.0], [hw, 0.025, hd], Tint::Main));
                if self == Chair {
                    p.push(bx([0.0, 0.7, -hd + 0.02], [hw, 0.25, 0.02], Tint::Main));
                }
                p
            }
            Sofa | Armchair => vec![
                bx([0.0, 0.22, 0.05], [hw, 0.22, hd - 0.05], Tint::Main),
                bx([0.0, 0.5, -hd + 0.1], [hw, 0.35, 0.1], Tint::Main),
                bx([-hw + 0.08, 0.35, 0.0], [0.08, 0.2, hd], Tint::Main),
                bx([hw - 0.08, 0.35, 0.0], [0.08, 0.2, hd], Tint::Main),
            ],
            Tv => vec![
                bx([0.0, 0.25, 0.0], [hw, 0.25, hd], Tint::Main),
                bx([0.0, 0.85, -0.05], [hw - 0.1, 0.35, 0.03], DARK),
            ],
            Fridge => vec![
                bx([0.0, 0.9, 0.0], [hw, 0.9, hd], Tint::Main),
                bx([hw - 0.1, 1.1, hd], [0.015, 0.25, 0.02], STEEL),
            ],
            Counter | Stove => vec![
                bx([0.0, 0.43, 0.0], [hw, 0.43, hd], Tint::Main),
                bx(
                    [0.0, 0.88, 0.0],
                    [hw, 0.02, hd],
                    if self == Stove { DARK } else { STEEL },
                ),
            ],
            Toilet => vec![
                Part::Cyl {
                    c: [0.0, 0.2, 0.1],
                    r: 0.2,
                    hh: 0.2,
                    tint: PORCELAIN,
                },
                bx([0.0, 0.55, -hd + 0.1], [hw, 0.25, 0.1], Tint::Main),
            ],
            Sink => vec![
                bx([0.0, 0.4, 0.0], [hw, 0.4, hd], Tint::Main),
                bx([0.0, 0.83, 0.0], [hw - 0.08, 0.03, hd - 0.08], PORCELAIN),
            ],
            Bathtub => vec![bx([0.0, 0.3, 0.0], [hw, 0.3, hd], Tint::Main)],
            Shelf | Bookshelf => {
                let h = if self == Shelf { 1.2 } else { 1.8 };
                vec![bx([0.0, h / 2.0, 0.0], [hw, h / 2.0, hd], Tint::Main)]
            }
            Plant => vec![
                Part::Cyl {
                    c: [0.0, 0.2, 0.0],
                    r: 0.18,
                    hh: 0.2,
                    tint: Tint::Main,
                },
                Part::Ball {
                    c: [0.0, 0.7, 0.0],
                    r: 0.25,
                    tint: LEAF,
                },
            ],
            Lamp => vec![
                Part::Cyl {
                    c: [0.0, 0.02, 0.0],
                    r: 0.15,
                    hh: 0.02,
                    tint: DARK,
                },
                Part::Cyl {
                    c: [0.0, 0.75, 0.0],
                    r: 0.02,
                    hh: 0.73,
                    tint: STEEL,
                },
                Part::Cyl {
                    c: [0.0, 1.55, 0.0],
                    r: 0.2,
                    hh: 0.15,
                    tint: Tint::Main,
                },
            ],
            Rug => vec![bx([0.0, 0.005, 0.0], [hw, 0.005, hd], Tint::Main)],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kind_lists_hold_every_kind_in_declaration_order() {
        assert_eq!(RoomKind::ALL.len(), 7);
        assert_eq!(FurnitureKind::ALL.len(), 25);
        assert!(RoomKind::ALL.windows(2).all(|w| w[0] < w[1]));
        assert!(FurnitureKind::ALL.windows(2).all(|w| w[0] < w[1]));
        // every kind a room furnishes is listed
        for r in RoomKind::ALL {
            let (must, may) = r.furniture();
            for f in must.iter().chain(may) {
                assert!(FurnitureKind::ALL.contains(f), "{f:?}");
            }
        }
    }
}
