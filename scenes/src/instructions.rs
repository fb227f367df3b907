//! Instruction generation (SPEC §2): a reference path is turned into events — the initial turn,
//! rooms left and entered, turns at viewpoints, landmarks passed, distances walked, the stopping
//! landmark — and each phrasing realises them with its own templates, synonyms, level of detail
//! and sentence joins, so that memorising one template does not work.

use rand::seq::SliceRandom;
use rand::Rng;

use crate::catalogue::{FurnitureKind, RoomKind, PALETTE};
use crate::geometry::{heading_of, wrap_angle, P2};
use crate::layout::House;

#[derive(Debug, Clone, PartialEq)]
enum Event {
    Orient(Turn),
    Exit(usize),
    Enter(usize),
    Turn(Turn),
    Pass(usize),
    Walk(f64),
    Stop {
        room: usize,
        landmark: Option<usize>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Turn {
    Left,
    Right,
    Around,
}

fn turn_of(delta: f64) -> Option<Turn> {
    let d = delta.to_degrees();
    if d.abs() > 135.0 {
        Some(Turn::Around)
    } else if d > 35.0 {
        Some(Turn::Left)
    } else if d < -35.0 {
        Some(Turn::Right)
    } else {
        None
    }
}

/// Rooms crossed walking the segment `a → b` (sampled every 0.2 m).
fn rooms_along(house: &House, a: P2, b: P2) -> Vec<usize> {
    let n = ((b - a).norm() / 0.2).ceil().max(1.0) as usize;
    let mut out: Vec<usize> = vec![];
    for i in 0..=n {
        if let Some(r) = house.room_at(a + (b - a) * (i as f64 / n as f64)) {
            if out.last() != Some(&r) {
                out.push(r);
            }
        }
    }
    out
}

fn nearest_furniture(house: &House, p: P2, max_m: f64, skip: &[usize]) -> Option<usize> {
    house
        .furniture
        .iter()
        .filter(|f| !skip.contains(&f.index))
        .map(|f| (f.bounds.distance(p), f.index))
        .filter(|(d, _)| *d <= max_m)
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, i)| i)
}

fn events(house: &House, path: &[P2], start_heading: f64) -> Vec<Event> {
    let mut ev = vec![];
    let first_dir = heading_of(path[1] - path[0]);
    if let Some(t) = turn_of(wrap_angle(first_dir - start_heading)) {
        ev.push(Event::Orient(t));
    }
    let start_room = house.room_at(path[0]);
    let mut current = start_room;
    let mut exited = false;
    let mut used: Vec<usize> = vec![];
    for i in 0..path.len() - 1 {
        let (a, b) = (path[i], path[i + 1]);
        if i > 0 {
            let before = heading_of(path[i] - path[i - 1]);
            if let Some(t) = turn_of(wrap_angle(heading_of(b - a) - before)) {
                ev.push(Event::Turn(t));
            }
        }
        let mut entered = false;
        for r in rooms_along(house, a, b) {
            if Some(r) != current {
                if !exited {
                    if let Some(s) = start_room {
                        ev.push(Event::Exit(s));
                    }
                    exited = true;
                }
                ev.push(Event::Enter(r));
                entered = true;
                current = Some(r);
            }
        }
        let len = (b - a).norm();
        if !entered && len > 2.2 {
            ev.push(Event::Walk(len));
        }
        if i + 1 < path.len() - 1 {
            if let Some(f) = nearest_furniture(house, b, 1.2, &used) {
                used.push(f);
                ev.push(Event::Pass(f));
            }
        }
    }
    let goal = path[path.len() - 1];
    let room = house.room_at(goal).or(current).unwrap_or(0);
    let landmark = nearest_furniture(house, goal, 2.0, &[]);
    ev.push(Event::Stop { room, landmark });
    ev
}

const NUMBERS: [&str; 8] = [
    "one", "two", "three", "four", "five", "six", "seven", "eight",
];

fn pick<'a, R: Rng>(rng: &mut R, xs: &[&'a str]) -> &'a str {
    xs.choose(rng).copied().unwrap_or("")
}

fn turn_word(t: Turn) -> &'static str {
    match t {
        Turn::Left => "left",
        Turn::Right => "right",
        Turn::Around => "around",
    }
}

/// Generates `n` phrasings of the instruction for `path` (viewpoint positions on the floor),
/// starting with heading `start_heading`.
pub fn generate<R: Rng>(
    house: &House,
    path: &[P2],
    start_heading: f64,
    n: usize,
    rng: &mut R,
) -> Vec<String> {
    let ev = events(house, path, start_heading);
    (0..n)
        .map(|variant| realise(house, &ev, variant, rng))
        .collect()
}

fn landmark<R: Rng>(house: &House, f: usize, rng: &mut R, colour: bool) -> String {
    let f = &house.furniture[f];
    let name = pick(rng, f.kind.names());
    if colour {
        format!("the {} {name}", f.colour)
    } else {
        format!("the {name}")
    }
}

fn room_name<R: Rng>(house: &House, r: usize, rng: &mut R) -> String {
    pick(rng, house.rooms[r].kind.names()).to_string()
}

fn realise<R: Rng>(house: &House, ev: &[Event], variant: usize, rng: &mut R) -> String {
    // variant 0: everything; 1: rooms and the goal; 2: turns, landmarks and distances
    let keep = |e: &Event| match variant % 3 {
        1 => !matches!(e, Event::Pass(_) | Event::Walk(_)),
        2 => !matches!(e, Event::Exit(_)),
        _ => true,
    };
    let mut clauses: Vec<String> = vec![];
    for e in ev.iter().filter(|e| keep(e)) {
        let colour = rng.gen_bool(0.8);
        let c = match e {
            Event::Orient(t) => match t {
                Turn::Around => pick(
                    rng,
                    &[
                        "turn around",
                        "turn around to face the other way",
                        "spin around",
                    ],
                )
                .to_string(),
                _ => format!("{} {}", pick(rng, &["turn", "face", "go"]), turn_word(*t)),
            },
            Event::Exit(r) => format!(
                "{} the {}",
                pick(
                    rng,
                    &["exit", "leave", "walk out of", "go out of", "step out of"]
                ),
                room_name(house, *r, rng)
            ),
            Event::Enter(r) => format!(
                "{} the {}",
                pick(
                    rng,
                    &[
                        "enter",
                        "go into",
                        "walk into",
                        "head into",
                        "continue into"
                    ]
                ),
                room_name(house, *r, rng)
            ),
            Event::Turn(t) => match t {
                Turn::Around => "turn around".to_string(),
                _ => {
                    let w = turn_word(*t);
                    match rng.gen_range(0..4) {
                        0 => format!("turn {w}"),
                        1 => format!("take a {w}"),
                        2 => format!("make a {w} turn"),
                        _ => format!("go {w}"),
                    }
                }
            },
            Event::Pass(f) => format!(
                "{} {}",
                pick(
                    rng,
                    &["walk past", "go past", "pass", "walk by", "continue past"]
                ),
                landmark(house, *f, rng, colour)
            ),
            Event::Walk(d) => {
                let m = (d.round() as usize).clamp(1, NUMBERS.len());
                if rng.gen_bool(0.5) {
                    format!(
                        "{} about {} meters",
                        pick(rng, &["walk forward", "go straight", "continue ahead"]),
                        NUMBERS[m - 1]
                    )
                } else {
                    pick(
                        rng,
                        &[
                            "go straight",
                            "walk straight ahead",
                            "keep going forward",
                            "continue straight",
                        ],
                    )
                    .to_string()
                }
            }
            Event::Stop { room, landmark: lm } => {
                let verb = pick(rng, &["stop", "wait", "come to a stop", "halt"]);
                let prep = pick(rng, &["next to", "near", "beside", "in front of", "by"]);
                match (lm, rng.gen_range(0..3)) {
                    (Some(f), 0) => format!(
                        "{verb} in the {} {prep} {}",
                        room_name(house, *room, rng),
                        landmark(house, *f, rng, colour)
                    ),
                    (Some(f), _) => format!("{verb} {prep} {}", landmark(house, *f, rng, colour)),
                    (None, _) => format!(
                        "{verb} {} the {}",
                        pick(rng, &["in", "inside", "once you are in"]),
                        room_name(house, *room, rng)
                    ),
                }
            }
        };
        clauses.push(c);
    }
    // sentence joins
    let mut text = String::new();
    let mut new_sentence = true;
    for (i, c) in clauses.iter().enumerate() {
        if i > 0 {
            let j = rng.gen_range(0..4);
            new_sentence = j == 0;
            text.push_str(match j {
                0 => ". ",
                1 => ", then ",
                2 => " and ",
                _ => ". Then ",
            });
            if j == 3 {
                new_sentence = false;
            }
        }
        if new_sentence {
            let mut ch = c.chars();
            if let Some(f) = ch.next() {
                text.extend(f.to_uppercase());
                text.push_str(ch.as_str());
            }
        } else {
            text.push_str(c);
        }
    }
    text.push('.');
    text
}

/// A controlled change of one class of an instruction's words, the rest of the text untouched:
/// what the grounding probe (`stbooster probe-instruction --other`) decides under to tell which
/// cues a policy reads. Each is a derangement of its vocabulary, so every word of the class
/// changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Perturbation {
    /// `left` ↔ `right` (`around` stays).
    Directions,
    /// Every room name → a name of the next room kind ([`RoomKind::ALL`] order, cyclic).
    Rooms,
    /// Every furniture name → a name of the next furniture kind, every palette colour → the next
    /// colour ([`FurnitureKind::ALL`], [`PALETTE`] order, cyclic).
    Objects,
}

/// The word-for-word substitutions of `p`, longest phrase first (so that `coffee table` is
/// replaced whole, not its `table`). A phrase two kinds share (`table`) follows the first.
fn substitutions(p: Perturbation) -> Vec<(&'static str, &'static str)> {
    fn shifted(out: &mut Vec<(&'static str, &'static str)>, names: &[&'static [&'static str]]) {
        for (k, ns) in names.iter().enumerate() {
            let next = names[(k + 1) % names.len()];
            for (j, &n) in ns.iter().enumerate() {
                if !out.iter().any(|(f, _)| *f == n) {
                    out.push((n, next[j % next.len()]));
                }
            }
        }
    }
    let mut out = vec![];
    match p {
        Perturbation::Directions => out.extend([("left", "right"), ("right", "left")]),
        Perturbation::Rooms => {
            let names: Vec<_> = RoomKind::ALL.iter().map(|k| k.names()).collect();
            shifted(&mut out, &names);
        }
        Perturbation::Objects => {
            let names: Vec<_> = FurnitureKind::ALL.iter().map(|k| k.names()).collect();
            shifted(&mut out, &names);
            let colours: Vec<&'static str> = PALETTE.iter().map(|(n, _)| *n).collect();
            for (i, &c) in colours.iter().enumerate() {
                out.push((c, colours[(i + 1) % colours.len()]));
            }
        }
    }
    out.sort_by_key(|(f, _)| std::cmp::Reverse(f.len()));
    out
}

/// `text` with the words of `p`'s class replaced (whole words, case-insensitive, a capital
/// first letter kept), in one pass: a replacement is never replaced again.
pub fn perturb(text: &str, p: Perturbation) -> String {
    let subs = substitutions(p);
    let chars: Vec<char> = text.chars().collect();
    let lower: Vec<char> = chars.iter().flat_map(|c| c.to_lowercase()).collect();
    // the vocabularies are ASCII; a text whose lower-casing changes its length is left alone
    if lower.len() != chars.len() {
        return text.to_string();
    }
    let is_word = |i: usize| chars.get(i).is_some_and(|c| c.is_alphanumeric());
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < chars.len() {
        let at_start = i == 0 || !is_word(i - 1);
        let hit = at_start
            .then(|| {
                subs.iter().find(|(from, _)| {
                    let n = from.chars().count();
                    i + n <= chars.len()
                        && lower[i..i + n].iter().copied().eq(from.chars())
                        && !is_word(i + n)
                })
            })
            .flatten();
        match hit {
            Some((from, to)) => {
                let mut t = to.chars();
                if chars[i].is_uppercase() {
                    if let Some(f) = t.next() {
                        out.extend(f.to_uppercase());
                    }
                }
                out.extend(t);
                i += from.chars().count();
            }
            None => {
                out.push(chars[i]);
                i += 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "Turn around and walk past the orange television, then make a left turn. \
        Exit the living room and head into the washroom, then go right. Stop in the kitchen \
        in front of the brown coffee table. Left of the bedside table is the bed in the bedroom.";

    #[test]
    fn directions_swap_left_and_right_only() {
        assert_eq!(
            perturb(TEXT, Perturbation::Directions),
            "Turn around and walk past the orange television, then make a right turn. \
        Exit the living room and head into the washroom, then go left. Stop in the kitchen \
        in front of the brown coffee table. Right of the bedside table is the bed in the bedroom."
        );
    }

    #[test]
    fn rooms_move_to_the_next_kind_whole_words_only() {
        // living room → kitchen, washroom (bathroom's 2nd) → dining room, kitchen → bedroom,
        // bedroom → bathroom; "bed" and "bedside" are not room words
        assert_eq!(
            perturb(TEXT, Perturbation::Rooms),
            "Turn around and walk past the orange television, then make a left turn. \
        Exit the kitchen and head into the dining room, then go right. Stop in the bedroom \
        in front of the brown coffee table. Left of the bedside table is the bed in the bathroom."
        );
    }

    #[test]
    fn objects_move_furniture_and_colours_to_the_next_longest_phrase_first() {
        // television (tv's 2nd name) → table (the next kind's); coffee table → tv; bedside table
        // (nightstand's 2nd) → closet; bed → nightstand; orange → purple, brown → orange
        // ("bedroom" keeps its "bed")
        assert_eq!(
            perturb(TEXT, Perturbation::Objects),
            "Turn around and walk past the purple table, then make a left turn. \
        Exit the living room and head into the washroom, then go right. Stop in the kitchen \
        in front of the orange tv. Left of the closet is the nightstand in the bedroom."
        );
    }

    #[test]
    fn every_word_of_a_class_changes_and_nothing_else() {
        for p in [
            Perturbation::Directions,
            Perturbation::Rooms,
            Perturbation::Objects,
        ] {
            for (from, to) in substitutions(p) {
                assert_ne!(from, to, "{p:?}");
                let s = format!("go to the {from} now");
                assert_eq!(perturb(&s, p), format!("go to the {to} now"), "{p:?}");
            }
            assert_eq!(perturb("walk straight ahead.", p), "walk straight ahead.");
        }
    }
}
