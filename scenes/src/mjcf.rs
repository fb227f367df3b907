//! MJCF for a house (MuJoCo's frame: z up). Habitat `(x, y, z)` is MuJoCo `(x, −z, y)`; boxes are
//! axis-aligned so half-extents map `(hx, hy, hz)` → `(hx, hz, hy)`. Obstacles collide with the
//! agent only (`contype 0`, `conaffinity 2`); floors, ceilings and rugs collide with nothing;
//! ceilings are in geom group 3 so that top-down renders can hide them (docs/BRIDGE.md).

use std::fmt::Write;

use crate::catalogue::RoomKind;
use crate::layout::{House, Prim};

fn rgb(c: [f32; 3]) -> String {
    format!("{:.3} {:.3} {:.3}", c[0], c[1], c[2])
}

fn f(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// The MJCF document of `house`.
pub fn house_mjcf(house: &House) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "<mujoco model=\"{}\">", house.scene_id);
    s.push_str("  <compiler angle=\"radian\"/>\n");
    s.push_str("  <option gravity=\"0 0 0\"/>\n");
    s.push_str("  <visual>\n    <headlight ambient=\"0.45 0.45 0.45\" diffuse=\"0.35 0.35 0.35\" specular=\"0 0 0\"/>\n    <quality shadowsize=\"0\" numquads=\"1\" numslices=\"16\" numstacks=\"8\"/>\n  </visual>\n");
    s.push_str("  <asset>\n");
    let mut kinds: Vec<RoomKind> = house.rooms.iter().map(|r| r.kind).collect();
    kinds.sort();
    kinds.dedup();
    for k in &kinds {
        let name = format!("{k:?}").to_lowercase();
        let look = house.look(*k);
        let [c1, c2] = look.floor_rgb;
        let _ = writeln!(
            s,
            "    <texture name=\"floor_{name}\" type=\"2d\" builtin=\"{}\" rgb1=\"{}\" rgb2=\"{}\" mark=\"random\" random=\"0.03\" markrgb=\"{}\" width=\"128\" height=\"128\"/>",
            look.floor_texture,
            rgb(c1),
            rgb(c2),
            rgb(c2)
        );
        let _ = writeln!(
            s,
            "    <material name=\"floor_{name}\" texture=\"floor_{name}\" texrepeat=\"2 2\" texuniform=\"true\"/>"
        );
        let w = look.wall_rgb;
        let _ = writeln!(
            s,
            "    <texture name=\"wall_{name}\" type=\"2d\" builtin=\"flat\" rgb1=\"{}\" mark=\"random\" random=\"0.02\" markrgb=\"{}\" width=\"64\" height=\"64\"/>",
            rgb(w),
            rgb(w.map(|v| v * 0.85))
        );
        let _ = writeln!(
            s,
            "    <material name=\"wall_{name}\" texture=\"wall_{name}\" texrepeat=\"2 2\" texuniform=\"true\"/>"
        );
    }
    s.push_str("  </asset>\n  <worldbody>\n");
    s.push_str("    <light name=\"sun\" directional=\"true\" pos=\"0 0 10\" dir=\"0.3 0.2 -1\" diffuse=\"0.35 0.35 0.33\" castshadow=\"false\"/>\n");
    s.push_str("    <light name=\"fill\" directional=\"true\" pos=\"0 0 10\" dir=\"-0.3 -0.4 -1\" diffuse=\"0.2 0.2 0.22\" castshadow=\"false\"/>\n");
    for room in &house.rooms {
        let r = room.rect;
        let c = r.centre();
        let name = format!("{:?}", room.kind).to_lowercase();
        let _ = writeln!(
            s,
            "    <geom name=\"floor_{}\" type=\"box\" pos=\"{} {} -0.005\" size=\"{} {} 0.005\" material=\"floor_{name}\" contype=\"0\" conaffinity=\"0\"/>",
            room.index,
            f(c.x),
            f(-c.y),
            f(r.width() / 2.0),
            f(r.depth() / 2.0)
        );
    }
    let fp = house.footprint;
    let fc = fp.centre();
    let _ = writeln!(
        s,
        "    <geom name=\"ceiling\" type=\"box\" pos=\"{} {} {}\" size=\"{} {} 0.005\" rgba=\"0.96 0.96 0.94 1\" group=\"3\" contype=\"0\" conaffinity=\"0\"/>",
        f(fc.x),
        f(-fc.y),
        f(house.wall_height_m + 0.005),
        f(fp.width() / 2.0),
        f(fp.depth() / 2.0)
    );
    for (i, w) in house.walls.iter().enumerate() {
        let c = w.rect.centre();
        let kind = format!("{:?}", house.rooms[w.room].kind).to_lowercase();
        let _ = writeln!(
            s,
            "    <geom name=\"wall_{i}\" type=\"box\" pos=\"{} {} {}\" size=\"{} {} {}\" material=\"wall_{kind}\" contype=\"0\" conaffinity=\"2\"/>",
            f(c.x),
            f(-c.y),
            f((w.y0 + w.y1) / 2.0),
            f(w.rect.width() / 2.0),
            f(w.rect.depth() / 2.0),
            f((w.y1 - w.y0) / 2.0)
        );
    }
    for fu in &house.furniture {
        let kind = format!("{:?}", fu.kind).to_lowercase();
        let coll = if fu.kind.walkable() {
            "contype=\"0\" conaffinity=\"0\""
        } else {
            "contype=\"0\" conaffinity=\"2\""
        };
        for (k, p) in fu.prims.iter().enumerate() {
            let name = format!("f{}_{kind}_{k}", fu.index);
            let _ = match p {
                Prim::Box { c, h, rgb: col } => writeln!(
                    s,
                    "    <geom name=\"{name}\" type=\"box\" pos=\"{} {} {}\" size=\"{} {} {}\" rgba=\"{} 1\" {coll}/>",
                    f(c[0]), f(-c[2]), f(c[1]), f(h[0]), f(h[2]), f(h[1]), rgb(*col)
                ),
                Prim::Cylinder { c, r, hh, rgb: col } => writeln!(
                    s,
                    "    <geom name=\"{name}\" type=\"cylinder\" pos=\"{} {} {}\" size=\"{} {}\" rgba=\"{} 1\" {coll}/>",
                    f(c[0]), f(-c[2]), f(c[1]), f(*r), f(*hh), rgb(*col)
                ),
                Prim::Sphere { c, r, rgb: col } => writeln!(
                    s,
                    "    <geom name=\"{name}\" type=\"sphere\" pos=\"{} {} {}\" size=\"{}\" rgba=\"{} 1\" {coll}/>",
                    f(c[0]), f(-c[2]), f(c[1]), f(*r), rgb(*col)
                ),
            };
        }
    }
    s.push_str("  </worldbody>\n</mujoco>\n");
    s
}
