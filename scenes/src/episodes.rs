//! R2R-CE episode files (SPEC §2): `{split}/{split}.json.gz` and the dense ground truth
//! `{split}/{split}_gt.json.gz`. The types follow the published R2R-CE schema field for field, so
//! real R2R-CE files (the word-vocabulary release and the `_BERTidx` release) load unchanged:
//! ids may be integers or strings, `instruction_vocab` is optional, unknown extra fields are
//! ignored. Malformed files fail with the file and the JSON path of the field at fault.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::atomic::write_atomic;
use crate::error::{Result, SceneError};

/// An episode id or trajectory id: R2R-CE uses integers, other datasets strings.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Id {
    Int(i64),
    Str(String),
}

impl std::fmt::Display for Id {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Id::Int(i) => write!(f, "{i}"),
            Id::Str(s) => f.write_str(s),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    pub geodesic_distance: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub position: [f64; 3],
    #[serde(default)]
    pub radius: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instruction {
    pub instruction_text: String,
    /// Word-vocabulary ids (padded with 0 to 200 in R2R-CE) or BERT token ids (`_BERTidx`).
    #[serde(default)]
    pub instruction_tokens: Vec<i64>,
}

/// One R2R-CE episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub episode_id: Id,
    pub trajectory_id: Id,
    pub scene_id: String,
    /// Habitat frame, metres.
    pub start_position: [f64; 3],
    /// Quaternion `[x, y, z, w]`.
    pub start_rotation: [f64; 4],
    pub info: EpisodeInfo,
    pub goals: Vec<Goal>,
    pub instruction: Instruction,
    pub reference_path: Vec<[f64; 3]>,
}

/// R2R-CE's word vocabulary block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Vocab {
    pub word_list: Vec<String>,
    pub word2idx_dict: BTreeMap<String, i64>,
    pub itos: Vec<String>,
    pub stoi: BTreeMap<String, i64>,
    pub num_vocab: usize,
    #[serde(rename = "UNK_INDEX")]
    pub unk_index: i64,
    #[serde(rename = "PAD_INDEX")]
    pub pad_index: i64,
}

impl Vocab {
    /// A vocabulary over `words` (sorted, deduplicated) after `<PAD>` = 0 and `<UNK>` = 1.
    pub fn build<'a>(words: impl IntoIterator<Item = &'a str>) -> Vocab {
        let mut set: Vec<String> = words.into_iter().map(str::to_string).collect();
        set.sort();
        set.dedup();
        let mut itos = vec!["<PAD>".to_string(), "<UNK>".to_string()];
        itos.extend(set);
        let stoi: BTreeMap<String, i64> = itos
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as i64))
            .collect();
        Vocab {
            word_list: itos.clone(),
            word2idx_dict: stoi.clone(),
            num_vocab: itos.len(),
            itos,
            stoi,
            unk_index: 1,
            pad_index: 0,
        }
    }

    /// This vocabulary with the words of `words` that it lacks appended (sorted, deduplicated):
    /// every word it has keeps its id.
    pub fn extended<'a>(&self, words: impl IntoIterator<Item = &'a str>) -> Vocab {
        let mut new: Vec<String> = words
            .into_iter()
            .filter(|w| !self.stoi.contains_key(*w))
            .map(str::to_string)
            .collect();
        new.sort();
        new.dedup();
        let mut itos = self.itos.clone();
        itos.extend(new);
        let stoi: BTreeMap<String, i64> = itos
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as i64))
            .collect();
        Vocab {
            word_list: itos.clone(),
            word2idx_dict: stoi.clone(),
            num_vocab: itos.len(),
            itos,
            stoi,
            unk_index: self.unk_index,
            pad_index: self.pad_index,
        }
    }

    /// Token ids of `text`, padded with `<PAD>` to `len` (R2R-CE: 200).
    pub fn encode(&self, text: &str, len: usize) -> Vec<i64> {
        let mut ids: Vec<i64> = tokenize(text)
            .map(|w| *self.stoi.get(w.as_str()).unwrap_or(&self.unk_index))
            .collect();
        ids.resize(len.max(ids.len()), self.pad_index);
        ids
    }
}

/// Lower-case word tokens (punctuation dropped), as R2R-CE's tokenizer.
pub fn tokenize(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !c.is_alphanumeric() && c != '\'')
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
}

/// A whole `{split}.json.gz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeFile {
    pub episodes: Vec<Episode>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction_vocab: Option<Vocab>,
}

/// One entry of `{split}_gt.json.gz`, keyed by episode id.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub locations: Vec<[f64; 3]>,
    pub actions: Vec<i64>,
    pub forward_steps: usize,
}

fn json_error(path: &Path, e: serde_path_to_error::Error<serde_json::Error>) -> SceneError {
    let field = e.path().to_string();
    SceneError::Json {
        path: path.to_path_buf(),
        field: if field == "." { "(root)".into() } else { field },
        message: e.into_inner().to_string(),
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    let raw = std::fs::read(path).map_err(|e| SceneError::io(path, e))?;
    if path.extension().is_some_and(|e| e == "gz") {
        let mut out = vec![];
        flate2::read::GzDecoder::new(&raw[..])
            .read_to_end(&mut out)
            .map_err(|e| SceneError::io(path, e))?;
        Ok(out)
    } else {
        Ok(raw)
    }
}

/// Reads JSON (gzipped when the name ends in `.gz`) into `T`, naming the failing field.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = read_bytes(path)?;
    let de = &mut serde_json::Deserializer::from_slice(&bytes);
    serde_path_to_error::deserialize(de).map_err(|e| json_error(path, e))
}

/// Writes `value` as JSON (gzipped for `.gz`) atomically: a temporary file, then a rename.
/// Gzip output carries no timestamp, so the same value gives the same bytes.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_vec(value).map_err(|e| SceneError::Json {
        path: path.to_path_buf(),
        field: "(root)".into(),
        message: e.to_string(),
    })?;
    let bytes = if path.extension().is_some_and(|e| e == "gz") {
        let mut enc = flate2::GzBuilder::new()
            .mtime(0)
            .write(Vec::new(), flate2::Compression::new(6));
        enc.write_all(&text).map_err(|e| SceneError::io(path, e))?;
        enc.finish().map_err(|e| SceneError::io(path, e))?
    } else {
        let mut t = text;
        t.push(b'\n');
        t
    };
    write_atomic(path, &bytes)
}

/// Reorders `selected` (indices into `episodes`) so that each scene's episodes run together,
/// scenes in the order of their first episode and episodes in their own order within a scene:
/// a simulator that loads a scene per change (habitat-sim's `.glb`) loads each once, as
/// habitat-lab's episode iterator groups by scene.
pub fn group_by_scene(selected: &mut [usize], episodes: &[Episode]) {
    let mut first: std::collections::HashMap<&str, usize> = std::collections::HashMap::new();
    for (k, &i) in selected.iter().enumerate() {
        if let Some(e) = episodes.get(i) {
            first.entry(e.scene_id.as_str()).or_insert(k);
        }
    }
    selected.sort_by_key(|&i| {
        episodes
            .get(i)
            .and_then(|e| first.get(e.scene_id.as_str()))
            .copied()
            .unwrap_or(usize::MAX)
    });
}

/// Paths of a split's episodes and ground-truth files under an episodes directory:
/// `S/S.json.gz` and `S/S_gt.json.gz`; when that does not exist and the split is `BASE_SUFFIX`
/// with `BASE/S.json.gz` present, that file and `BASE/BASE_gt.json.gz` (the R2R-CE release's
/// layout: `val_unseen/val_unseen_bertidx.json.gz` beside `val_unseen/val_unseen_gt.json.gz`).
pub fn split_paths(episodes_dir: &Path, split: &str) -> (PathBuf, PathBuf) {
    let d = episodes_dir.join(split);
    let own = (
        d.join(format!("{split}.json.gz")),
        d.join(format!("{split}_gt.json.gz")),
    );
    if own.0.exists() {
        return own;
    }
    if let Some((base, _)) = split.rsplit_once('_') {
        let b = episodes_dir.join(base);
        let inside = b.join(format!("{split}.json.gz"));
        if inside.is_file() {
            return (inside, b.join(format!("{base}_gt.json.gz")));
        }
    }
    own
}

/// Loads a split's episodes and checks what serde cannot: finite numbers, non-empty goals and
/// reference paths, unique episode ids, a non-negative `info.geodesic_distance`, positive goal
/// radii and start heights within [`MAX_ABS_HEIGHT_M`].
pub fn load_split(episodes_dir: &Path, split: &str) -> Result<EpisodeFile> {
    let (path, _) = split_paths(episodes_dir, split);
    let file: EpisodeFile = read_json(&path)?;
    validate(&path, &file)?;
    Ok(file)
}

/// The largest height (habitat `y`, metres) a start position may have: Matterport3D's
/// buildings span a few storeys, the generated houses one floor at 0.
pub const MAX_ABS_HEIGHT_M: f64 = 100.0;

/// Loads a split's dense ground truth.
pub fn load_ground_truth(
    episodes_dir: &Path,
    split: &str,
) -> Result<BTreeMap<String, GroundTruth>> {
    let (_, path) = split_paths(episodes_dir, split);
    read_json(&path)
}

fn validate(path: &Path, file: &EpisodeFile) -> Result<()> {
    // by the id's text, which is how runs and ground truth key episodes (1 and "1" are one id)
    let mut seen: std::collections::HashMap<String, usize> = Default::default();
    for (i, ep) in file.episodes.iter().enumerate() {
        let bad = |field: &str, value: String, message: &str| SceneError::Invalid {
            path: path.to_path_buf(),
            field: format!("episodes[{i}].{field}"),
            value,
            message: message.into(),
        };
        if ep.start_position.iter().any(|v| !v.is_finite()) {
            return Err(bad(
                "start_position",
                format!("{:?}", ep.start_position),
                "must be finite",
            ));
        }
        let qn: f64 = ep.start_rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(qn - 1.0).abs().lt(&1e-2) {
            return Err(bad(
                "start_rotation",
                format!("{:?}", ep.start_rotation),
                "must be a unit quaternion [x, y, z, w]",
            ));
        }
        if let Some(j) = seen.insert(ep.episode_id.to_string(), i) {
            return Err(bad(
                "episode_id",
                ep.episode_id.to_string(),
                &format!("repeats the id of episodes[{j}]: episode ids must be unique"),
            ));
        }
        if ep.start_position[1].abs() > MAX_ABS_HEIGHT_M {
            return Err(bad(
                "start_position",
                format!("{:?}", ep.start_position),
                &format!("the height y is more than {MAX_ABS_HEIGHT_M} m from 0: not a floor of any scene"),
            ));
        }
        let d = ep.info.geodesic_distance;
        if !(d.is_finite() && d >= 0.0) {
            return Err(bad(
                "info.geodesic_distance",
                d.to_string(),
                "must be a finite distance ≥ 0 (metres)",
            ));
        }
        for (k, g) in ep.goals.iter().enumerate() {
            if g.position.iter().any(|v| !v.is_finite()) {
                return Err(bad(
                    &format!("goals[{k}].position"),
                    format!("{:?}", g.position),
                    "must be finite",
                ));
            }
            if let Some(r) = g.radius.filter(|r| !(r.is_finite() && *r > 0.0)) {
                return Err(bad(
                    &format!("goals[{k}].radius"),
                    r.to_string(),
                    "must be a finite distance > 0 (metres)",
                ));
            }
        }
        if let Some(k) = ep
            .reference_path
            .iter()
            .position(|q| q.iter().any(|v| !v.is_finite()))
        {
            return Err(bad(
                &format!("reference_path[{k}]"),
                format!("{:?}", ep.reference_path[k]),
                "must be finite",
            ));
        }
        if ep.goals.is_empty() {
            return Err(bad(
                "goals",
                "[]".into(),
                "an episode needs at least one goal",
            ));
        }
        if ep.reference_path.is_empty() {
            return Err(bad(
                "reference_path",
                "[]".into(),
                "must hold at least one point",
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {

    #[test]
    fn episodes_group_by_scene_in_first_appearance_order() {
        let ep = |id: u64, scene: &str| -> Episode {
            serde_json::from_value(serde_json::json!({
                "episode_id": id, "trajectory_id": id, "scene_id": scene,
                "start_position": [0.0, 0.0, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
                "info": {"geodesic_distance": 1.0},
                "goals": [{"position": [1.0, 0.0, 0.0], "radius": 3.0}],
                "instruction": {"instruction_text": "go", "instruction_tokens": [1]},
                "reference_path": [[0.0, 0.0, 0.0]]
            }))
            .unwrap()
        };
        let eps = vec![ep(0, "b"), ep(1, "a"), ep(2, "b"), ep(3, "c"), ep(4, "a")];
        let mut sel = vec![0, 1, 2, 3, 4];
        group_by_scene(&mut sel, &eps);
        assert_eq!(sel, vec![0, 2, 1, 4, 3]);
        // a selection's own order decides: the first selected episode's scene leads
        let mut sel = vec![4, 3, 0, 1];
        group_by_scene(&mut sel, &eps);
        assert_eq!(sel, vec![4, 1, 3, 0]);
    }

    #[test]
    fn the_r2r_ce_release_layout_is_read_where_it_lies() {
        let d = tempfile::tempdir().unwrap();
        let v = d.path().join("val_unseen");
        std::fs::create_dir_all(&v).unwrap();
        std::fs::write(v.join("val_unseen_bertidx.json.gz"), b"").unwrap();
        assert_eq!(
            split_paths(d.path(), "val_unseen_bertidx"),
            (
                v.join("val_unseen_bertidx.json.gz"),
                v.join("val_unseen_gt.json.gz")
            )
        );
        // the split's own directory wins; a split without either names its own path
        let own = d.path().join("val_unseen_bertidx");
        std::fs::create_dir_all(&own).unwrap();
        std::fs::write(own.join("val_unseen_bertidx.json.gz"), b"").unwrap();
        assert_eq!(
            split_paths(d.path(), "val_unseen_bertidx").0,
            own.join("val_unseen_bertidx.json.gz")
        );
        assert_eq!(
            split_paths(d.path(), "test_x").0,
            d.path().join("test_x").join("test_x.json.gz")
        );
    }

    use super::*;

    #[test]
    fn an_extended_vocabulary_keeps_every_id() {
        let v = Vocab::build(["walk", "the", "kitchen"]);
        let e = v.extended(["zebra", "apple", "the", "apple"]);
        for (w, i) in &v.stoi {
            assert_eq!(e.stoi[w], *i, "{w}");
        }
        assert_eq!(e.itos[v.itos.len()..], ["apple", "zebra"]);
        assert_eq!(e.num_vocab, v.num_vocab + 2);
        assert_eq!(
            e.encode("the apple", 3),
            vec![v.stoi["the"], e.stoi["apple"], 0]
        );
    }

    /// An excerpt written by hand in exactly the R2R-CE v1-3 schema (integer ids, vocabulary
    /// block, tokens padded to 200 in the real files).
    const R2R_CE: &str = r#"{"episodes": [{"episode_id": 1, "trajectory_id": 4, "scene_id": "mp3d/7y3sRwLe3Va/7y3sRwLe3Va.glb", "start_position": [-16.267200469970703, 0.1518409252166748, 0.7131189703941345], "start_rotation": [0, 0.9996342451582179, 0, 0.027044334145706258], "info": {"geodesic_distance": 9.892542839050293}, "goals": [{"position": [-12.295299530029297, 0.1518409252166748, 3.5908100605010986], "radius": 3.0}], "instruction": {"instruction_text": "Walk past the dining table and stop at the stairs. ", "instruction_tokens": [2384, 1589, 2202, 672, 2202, 2100, 0, 0]}, "reference_path": [[-16.267200469970703, 0.1518409252166748, 0.7131189703941345], [-12.295299530029297, 0.1518409252166748, 3.5908100605010986]]}], "instruction_vocab": {"word_list": ["<PAD>", "<UNK>"], "word2idx_dict": {"<PAD>": 0, "<UNK>": 1}, "itos": ["<PAD>", "<UNK>"], "stoi": {"<PAD>": 0, "<UNK>": 1}, "num_vocab": 2, "UNK_INDEX": 1, "PAD_INDEX": 0}}"#;

    /// The `_BERTidx` release: BERT ids as tokens, no vocabulary block, string ids.
    const R2R_CE_BERT: &str = r#"{"episodes": [{"episode_id": "77", "trajectory_id": "19", "scene_id": "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb", "start_position": [1.0, 0.17, -2.5], "start_rotation": [0.0, 0.38268343236, 0.0, 0.92387953251], "info": {"geodesic_distance": 7.25}, "goals": [{"position": [3.5, 0.17, 2.0], "radius": 3.0}], "instruction": {"instruction_text": "Turn left and go into the bedroom.", "instruction_tokens": [101, 2735, 2187, 1998, 2175, 2046, 1996, 5010, 1012, 102]}, "reference_path": [[1.0, 0.17, -2.5], [3.5, 0.17, 2.0]]}]}"#;

    fn write(dir: &Path, split: &str, text: &str) {
        let (p, _) = split_paths(dir, split);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        let mut enc = flate2::write::GzEncoder::new(
            std::fs::File::create(&p).unwrap(),
            flate2::Compression::default(),
        );
        enc.write_all(text.as_bytes()).unwrap();
        enc.finish().unwrap();
    }

    #[test]
    fn loads_real_r2r_ce_files_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), "val_unseen", R2R_CE);
        let f = load_split(dir.path(), "val_unseen").unwrap();
        assert_eq!(f.episodes[0].episode_id, Id::Int(1));
        assert_eq!(f.episodes[0].goals[0].radius, Some(3.0));
        assert_eq!(f.instruction_vocab.as_ref().unwrap().num_vocab, 2);
        assert_eq!(f.episodes[0].instruction.instruction_tokens[0], 2384);

        write(dir.path(), "train", R2R_CE_BERT);
        let b = load_split(dir.path(), "train").unwrap();
        assert_eq!(b.episodes[0].episode_id, Id::Str("77".into()));
        assert!(b.instruction_vocab.is_none());
        assert_eq!(b.episodes[0].instruction.instruction_tokens[0], 101);
    }

    #[test]
    fn malformed_episode_names_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let broken = R2R_CE.replace(
            "\"start_position\": [-16.267200469970703, 0.1518409252166748, 0.7131189703941345]",
            "\"start_position\": [1.0, 2.0]",
        );
        write(dir.path(), "val_seen", &broken);
        let err = load_split(dir.path(), "val_seen").unwrap_err().to_string();
        assert!(err.contains("val_seen.json.gz"), "{err}");
        assert!(err.contains("episodes[0].start_position"), "{err}");

        let not_unit = R2R_CE.replace(
            "[0, 0.9996342451582179, 0, 0.027044334145706258]",
            "[0, 2, 0, 0]",
        );
        write(dir.path(), "test", &not_unit);
        let err = load_split(dir.path(), "test").unwrap_err().to_string();
        assert!(err.contains("episodes[0].start_rotation"), "{err}");
    }

    /// Regression (issue 19): repeated ids (a resume then dropped records), a negative
    /// geodesic distance (SPL −0.1), a negative goal radius and a start 1 km up all loaded.
    #[test]
    fn repeated_ids_negative_distances_and_radii_and_absurd_heights_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        // the excerpt's episode twice: the same id
        let start = R2R_CE.find("{\"episode_id\"").unwrap();
        let end = R2R_CE.find("], \"instruction_vocab\"").unwrap();
        let ep = &R2R_CE[start..end];
        let two = format!("{{\"episodes\": [{ep}, {ep}]}}");
        write(dir.path(), "dup", &two);
        let err = load_split(dir.path(), "dup").unwrap_err().to_string();
        assert!(
            err.contains("dup.json.gz")
                && err.contains("episodes[1].episode_id")
                && err.contains("= 1")
                && err.contains("episodes[0]"),
            "{err}"
        );
        let cases = [
            (
                "\"geodesic_distance\": 9.892542839050293",
                "\"geodesic_distance\": -1",
                "episodes[0].info.geodesic_distance",
            ),
            (
                "\"radius\": 3.0",
                "\"radius\": -3.0",
                "episodes[0].goals[0].radius",
            ),
            (
                "\"radius\": 3.0",
                "\"radius\": 0",
                "episodes[0].goals[0].radius",
            ),
            (
                "[-16.267200469970703, 0.1518409252166748, 0.7131189703941345], \"start_rotation\"",
                "[-16.267200469970703, 1000.0, 0.7131189703941345], \"start_rotation\"",
                "episodes[0].start_position",
            ),
        ];
        for (from, to, field) in cases {
            assert!(R2R_CE.contains(from), "{from}");
            write(dir.path(), "bad", &R2R_CE.replacen(from, to, 1));
            let err = load_split(dir.path(), "bad").unwrap_err().to_string();
            assert!(
                err.contains("bad.json.gz") && err.contains(field),
                "{to}: {err}"
            );
        }
    }

    #[test]
    fn gzip_output_is_byte_stable() {
        let dir = tempfile::tempdir().unwrap();
        let f: EpisodeFile = serde_json::from_str(R2R_CE).unwrap();
        let p = dir.path().join("a.json.gz");
        write_json(&p, &f).unwrap();
        let a = std::fs::read(&p).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(1100));
        write_json(&p, &f).unwrap();
        assert_eq!(a, std::fs::read(&p).unwrap());
        let back: EpisodeFile = read_json(&p).unwrap();
        assert_eq!(back, f);
    }

    #[test]
    fn vocab_encodes_and_pads() {
        let v = Vocab::build(["walk", "past", "the", "sofa"]);
        let ids = v.encode("Walk past the red sofa.", 8);
        assert_eq!(ids.len(), 8);
        assert_eq!(ids[3], v.unk_index);
        assert_eq!(ids[7], 0);
    }
}
