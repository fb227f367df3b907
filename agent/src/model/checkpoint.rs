//! Checkpoints: safetensors files whose metadata carries the config they were made with
//! (`stbooster.config`, JSON) and a checksum of the tensors (`stbooster.checksum`); the header's
//! maps are written sorted, so that files are byte-stable. Loading verifies the checksum (a
//! file written before checksums existed loads with a warning), checks the config against the
//! one asked for, and every tensor's presence and shape, naming what is wrong. Writing is
//! atomic.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use safetensors::tensor::{Dtype, TensorView};

/// Metadata key holding the config JSON.
pub const CONFIG_KEY: &str = "stbooster.config";

/// Metadata key holding the checksum of the tensors ([`tensor_checksum`]).
pub const CHECKSUM_KEY: &str = "stbooster.checksum";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a safetensors file: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: tensor `{tensor}` is missing")]
    Missing { path: PathBuf, tensor: String },
    #[error("{path}: tensor `{tensor}` has shape {got:?}, the model expects {expected:?}")]
    Shape {
        path: PathBuf,
        tensor: String,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("{path}: tensor `{tensor}` has dtype {got}, expected F32 or F16")]
    Dtype {
        path: PathBuf,
        tensor: String,
        got: String,
    },
    #[error("{path}: made with another config (metadata `{CONFIG_KEY}` differs: {detail}); pass the config it was trained with, or a checkpoint of this one")]
    ConfigMismatch { path: PathBuf, detail: String },
    #[error("{path}: {message}")]
    Tensor { path: PathBuf, message: String },
    #[error("{path}: the tensors do not match the checksum stored with them (metadata `{CHECKSUM_KEY}` = {stored}, the data gives {computed}): the file is damaged; use another copy or retrain")]
    Checksum {
        path: PathBuf,
        stored: String,
        computed: String,
    },
}

/// FNV-1a over bytes, continuing from `h`.
pub fn fnv(h: u64, bytes: &[u8]) -> u64 {
    bytes
        .iter()
        .fold(h, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// FNV-1a (64 bits) over every tensor in name order: its name, dtype, shape and data bytes.
/// Any change of one byte changes it (each FNV step is a bijection of the running hash).
pub fn tensor_checksum<'a>(
    tensors: impl IntoIterator<Item = (&'a str, Dtype, &'a [usize], &'a [u8])>,
) -> String {
    let mut sorted: Vec<_> = tensors.into_iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for (name, dtype, shape, data) in sorted {
        h = fnv(h, name.as_bytes());
        h = fnv(h, &[0]);
        h = fnv(h, format!("{dtype:?}").as_bytes());
        for d in shape {
            h = fnv(h, &(*d as u64).to_le_bytes());
        }
        h = fnv(h, &(data.len() as u64).to_le_bytes());
        h = fnv(h, data);
    }
    format!("fnv1a64:{h:016x}")
}

/// Checks the stored checksum of a deserialised file against its tensors; a file without
/// one (written before checksums existed, such as the checkpoint shipped until session 14)
/// passes with a warning.
fn verify_checksum(path: &Path, bytes: &[u8], st: &safetensors::SafeTensors) -> Result<()> {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| format_error(path, e))?;
    let Some(stored) = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(CHECKSUM_KEY).cloned())
    else {
        tracing::warn!(
            file = %path.display(),
            "checkpoint has no `{CHECKSUM_KEY}` (written before checksums existed): its tensors cannot be verified"
        );
        return Ok(());
    };
    let views = st.tensors();
    let computed = tensor_checksum(
        views
            .iter()
            .map(|(n, v)| (n.as_str(), v.dtype(), v.shape(), v.data())),
    );
    if computed != stored {
        return Err(CheckpointError::Checksum {
            path: path.to_path_buf(),
            stored,
            computed,
        });
    }
    Ok(())
}

type Result<T> = std::result::Result<T, CheckpointError>;

/// Saves every variable of `vars` with `config_json` in the metadata, atomically.
pub fn save(vars: &VarMap, config_json: &str, path: &Path) -> Result<()> {
    save_with(vars, &[], &[], config_json, path)
}

/// [`save`] plus `extra` tensors (an optimiser's moments) and `extra_meta` entries (a training
/// run's iteration and RNG state), in one atomically written file. The model's loaders ignore
/// what they do not ask for, so a training checkpoint is also a model checkpoint.
pub fn save_with(
    vars: &VarMap,
    extra: &[(String, Tensor)],
    extra_meta: &[(String, String)],
    config_json: &str,
    path: &Path,
) -> Result<()> {
    let mut all = var_tensors(vars, &[], path)?;
    all.extend(extra.iter().cloned());
    let mut meta = vec![(CONFIG_KEY.to_string(), config_json.to_string())];
    meta.extend(extra_meta.iter().cloned());
    write_tensors(all, Dtype::F32, meta, path)
}

/// [`save`] with the values of some variables replaced (`replace`, by name: a moving average of
/// the trained ones), atomically. A name that is not a variable of `vars` is an error.
pub fn save_replacing(
    vars: &VarMap,
    replace: &[(String, Tensor)],
    config_json: &str,
    path: &Path,
) -> Result<()> {
    let mut all = var_tensors(vars, &[], path)?;
    for (name, t) in replace {
        let slot =
            all.iter_mut()
                .find(|(n, _)| n == name)
                .ok_or_else(|| CheckpointError::Missing {
                    path: path.to_path_buf(),
                    tensor: name.clone(),
                })?;
        slot.1 = t.clone();
    }
    write_tensors(
        all,
        Dtype::F32,
        vec![(CONFIG_KEY.to_string(), config_json.to_string())],
        path,
    )
}

/// The variables of `vars` outside the `omit` prefixes, by name.
fn var_tensors(vars: &VarMap, omit: &[String], path: &Path) -> Result<Vec<(String, Tensor)>> {
    let data = vars.data().lock().map_err(|_| CheckpointError::Tensor {
        path: path.to_path_buf(),
        message: "variable map lock poisoned".into(),
    })?;
    Ok(data
        .iter()
        .filter(|(n, _)| !omit.iter().any(|p| n.starts_with(p.as_str())))
        .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
        .collect())
}

/// safetensors writes its header's maps in hash order, so two saves of the same tensors and
/// metadata differ in bytes; this rewrites the header with every map sorted by key (the same
/// characters, so the same length and offsets). Unchanged when anything does not fit.
fn canonical_header(mut bytes: Vec<u8>) -> Vec<u8> {
    use std::collections::BTreeMap;
    let Some(n) = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
    else {
        return bytes;
    };
    let end = 8 + n as usize;
    let Some(header) = bytes.get(8..end).and_then(|h| std::str::from_utf8(h).ok()) else {
        return bytes;
    };
    let trimmed = header.trim_end();
    let Ok(top) = serde_json::from_str::<BTreeMap<String, serde_json::Value>>(trimmed) else {
        return bytes;
    };
    let mut sorted: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    for (k, v) in top {
        let v = match serde_json::from_value::<BTreeMap<String, serde_json::Value>>(v.clone()) {
            Ok(m) if k == "__metadata__" => serde_json::to_value(m).unwrap_or(v),
            _ => v,
        };
        sorted.insert(k, v);
    }
    let Ok(text) = serde_json::to_string(&sorted) else {
        return bytes;
    };
    if text.len() != trimmed.len() {
        return bytes;
    }
    bytes[8..8 + text.len()].copy_from_slice(text.as_bytes());
    bytes
}

/// Writes named tensors, sorted by name, as `dtype` (F32 or F16) with `meta`, atomically.
fn write_tensors(
    mut all: Vec<(String, Tensor)>,
    dtype: Dtype,
    meta: Vec<(String, String)>,
    path: &Path,
) -> Result<()> {
    all.sort_by(|a, b| a.0.cmp(&b.0));
    let terr = |e: candle_core::Error| CheckpointError::Tensor {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(all.len());
    for (name, t) in all {
        let t = t.to_dtype(DType::F32).map_err(terr)?;
        let v: Vec<f32> = t.flatten_all().and_then(|f| f.to_vec1()).map_err(terr)?;
        let bytes: Vec<u8> = match dtype {
            Dtype::F16 => v
                .iter()
                .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                .collect(),
            _ => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        };
        owned.push((name, t.dims().to_vec(), bytes));
    }
    let views: Vec<(String, TensorView)> = owned
        .iter()
        .map(|(n, s, b)| {
            TensorView::new(dtype, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| CheckpointError::Tensor {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })
        })
        .collect::<Result<_>>()?;
    let mut meta: HashMap<String, String> = meta.into_iter().collect();
    let checksum = tensor_checksum(
        owned
            .iter()
            .map(|(n, shape, b)| (n.as_str(), dtype, shape.as_slice(), b.as_slice())),
    );
    meta.insert(CHECKSUM_KEY.to_string(), checksum);
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| format_error(path, e))?;
    let bytes = canonical_header(bytes);
    stbooster_scenes::atomic::write_atomic(path, &bytes).map_err(|e| CheckpointError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    })
}

/// Metadata key listing the variable-name prefixes a compact checkpoint leaves out.
pub const OMITTED_KEY: &str = "stbooster.omitted";

/// A tensor's values as f32 (F32 or F16 storage); `None` for other dtypes.
fn values(view: &TensorView) -> Option<Vec<f32>> {
    match view.dtype() {
        Dtype::F32 => Some(
            view.data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        Dtype::F16 => Some(
            view.data()
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        _ => None,
    }
}

fn omitted_prefixes(path: &Path) -> Result<Vec<String>> {
    match read_metadata(path, OMITTED_KEY)? {
        None => Ok(vec![]),
        Some(s) => serde_json::from_str(&s)
            .map_err(|e| format_error(path, format!("`{OMITTED_KEY}`: {e}"))),
    }
}

/// A compact checkpoint for shipping: the variables under `omit` prefixes are left out (they
/// are loaded from the pretrained encoder files instead, e.g. a frozen text encoder), the rest
/// stored as F16. Loading converts back to F32; the file records what it omits.
pub fn save_compact(vars: &VarMap, omit: &[String], config_json: &str, path: &Path) -> Result<()> {
    let all = var_tensors(vars, omit, path)?;
    let omit_json = serde_json::to_string(omit).unwrap_or_else(|_| "[]".into());
    let meta = vec![
        (CONFIG_KEY.to_string(), config_json.to_string()),
        (OMITTED_KEY.to_string(), omit_json),
    ];
    write_tensors(all, Dtype::F16, meta, path)
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn format_error(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// One metadata entry of a checkpoint (`None` when absent).
pub fn read_metadata(path: &Path, key: &str) -> Result<Option<String>> {
    let bytes = read_bytes(path)?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| format_error(path, e))?;
    Ok(meta.metadata().as_ref().and_then(|m| m.get(key).cloned()))
}

/// Every F32 tensor whose name starts with `prefix`, the prefix stripped (an optimiser's state).
pub fn read_prefixed(
    path: &Path,
    prefix: &str,
) -> Result<std::collections::BTreeMap<String, Tensor>> {
    let bytes = read_bytes(path)?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format_error(path, e))?;
    verify_checksum(path, &bytes, &st)?;
    let mut out = std::collections::BTreeMap::new();
    for (name, view) in st.tensors() {
        let Some(short) = name.strip_prefix(prefix) else {
            continue;
        };
        if view.dtype() != Dtype::F32 {
            return Err(CheckpointError::Dtype {
                path: path.to_path_buf(),
                tensor: name.clone(),
                got: format!("{:?}", view.dtype()),
            });
        }
        let vals = values(&view).unwrap_or_default();
        let t = Tensor::from_vec(vals, view.shape(), &Device::Cpu).map_err(|e| {
            CheckpointError::Tensor {
                path: path.to_path_buf(),
                message: format!("{name}: {e}"),
            }
        })?;
        out.insert(short.to_string(), t);
    }
    Ok(out)
}

/// Reads the config JSON stored in a checkpoint.
pub fn read_config(path: &Path) -> Result<String> {
    read_metadata(path, CONFIG_KEY)?
        .ok_or_else(|| format_error(path, format!("no `{CONFIG_KEY}` in the metadata")))
}

/// Loads a checkpoint into `vars` (which the model built): every variable must be in the file
/// with its shape; when `expected_config` is given the stored config must equal it.
pub fn load(vars: &VarMap, path: &Path, expected_config: Option<&str>) -> Result<()> {
    load_matching(vars, path, expected_config, &[])
}

/// [`load`], the config compared without the fields at the dotted paths in `ignore` (switches
/// that change what runs, not which weights exist, e.g. `model.gah_use`).
pub fn load_matching(
    vars: &VarMap,
    path: &Path,
    expected_config: Option<&str>,
    ignore: &[&str],
) -> Result<()> {
    load_starting(vars, path, expected_config, ignore, &[], &[])
}

/// [`load_matching`] for the weights a run starts from: a variable under one of the `fresh`
/// prefixes that the file lacks keeps the value the model was built with (a part the run adds,
/// such as MLM's language-to-vision layers on a checkpoint trained without them).
pub fn load_starting(
    vars: &VarMap,
    path: &Path,
    expected_config: Option<&str>,
    ignore: &[&str],
    fresh: &[&str],
    only: &[String],
) -> Result<()> {
    let bytes = read_bytes(path)?;
    if let Some(want) = expected_config {
        let got = read_config(path)?;
        let parse = |s: &str| {
            serde_json::from_str::<serde_json::Value>(s)
                .ok()
                .map(|v| without(v, ignore))
        };
        let (g, w) = (parse(&got), parse(want));
        if g != w {
            let text = |v: Option<serde_json::Value>| v.map(|v| v.to_string()).unwrap_or_default();
            return Err(CheckpointError::ConfigMismatch {
                path: path.to_path_buf(),
                detail: first_difference(&text(g), &text(w)),
            });
        }
    }
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format_error(path, e))?;
    verify_checksum(path, &bytes, &st)?;
    let omitted = omitted_prefixes(path)?;
    let data = vars.data().lock().map_err(|_| CheckpointError::Tensor {
        path: path.to_path_buf(),
        message: "variable map lock poisoned".into(),
    })?;
    if let Some(p) = only
        .iter()
        .find(|p| !data.keys().any(|n| n.starts_with(p.as_str())))
    {
        return Err(CheckpointError::Tensor {
            path: path.to_path_buf(),
            message: format!("--init-only `{p}` names no variable of the model"),
        });
    }
    let mut names: Vec<&String> = data
        .keys()
        .filter(|n| only.is_empty() || only.iter().any(|p| n.starts_with(p.as_str())))
        .collect();
    names.sort();
    for name in names {
        let var = &data[name];
        if omitted.iter().any(|p| name.starts_with(p.as_str())) {
            // a compact checkpoint leaves out what equals the pretrained encoder it came from
            continue;
        }
        let view = match st.tensor(name) {
            Ok(v) => v,
            Err(_) if fresh.iter().any(|p| name.starts_with(p)) => continue,
            Err(_) => {
                return Err(CheckpointError::Missing {
                    path: path.to_path_buf(),
                    tensor: name.clone(),
                })
            }
        };
        if view.shape() != var.dims() {
            return Err(CheckpointError::Shape {
                path: path.to_path_buf(),
                tensor: name.clone(),
                got: view.shape().to_vec(),
                expected: var.dims().to_vec(),
            });
        }
        let vals = values(&view).ok_or_else(|| CheckpointError::Dtype {
            path: path.to_path_buf(),
            tensor: name.clone(),
            got: format!("{:?}", view.dtype()),
        })?;
        let t = Tensor::from_vec(vals, view.shape(), &Device::Cpu)
            .and_then(|t| t.to_device(var.device()))
            .map_err(|e| CheckpointError::Tensor {
                path: path.to_path_buf(),
                message: format!("{name}: {e}"),
            })?;
        var.set(&t).map_err(|e| CheckpointError::Tensor {
            path: path.to_path_buf(),
            message: format!("{name}: {e}"),
        })?;
    }
    Ok(())
}

/// `v` without the fields at the dotted paths `ignore`.
fn without(mut v: serde_json::Value, ignore: &[&str]) -> serde_json::Value {
    for p in ignore {
        let mut keys: Vec<&str> = p.split('.').collect();
        let Some(last) = keys.pop() else { continue };
        let parent = keys.into_iter().try_fold(&mut v, |node, k| node.get_mut(k));
        if let Some(serde_json::Value::Object(m)) = parent {
            m.remove(last);
        }
    }
    v
}

/// The first top-level config field whose value differs, for the mismatch message.
fn first_difference(got: &str, want: &str) -> String {
    let g: serde_json::Value = serde_json::from_str(got).unwrap_or_default();
    let w: serde_json::Value = serde_json::from_str(want).unwrap_or_default();
    fn walk(prefix: &str, g: &serde_json::Value, w: &serde_json::Value) -> Option<String> {
        match (g, w) {
            (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
                let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
                keys.sort();
                keys.dedup();
                keys.into_iter().find_map(|k| {
                    let p = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    match (a.get(k), b.get(k)) {
                        (Some(x), Some(y)) => walk(&p, x, y),
                        (x, y) => Some(format!("`{p}`: checkpoint {x:?}, config {y:?}")),
                    }
                })
            }
            _ if g != w => Some(format!("`{prefix}`: checkpoint {g}, config {w}")),
            _ => None,
        }
    }
    walk("", &g, &w).unwrap_or_else(|| "unparsable config".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::{linear, VarBuilder};

    fn model(vm: &VarMap, out: usize) -> candle_nn::Linear {
        let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
        linear(4, out, vb.pp("head")).unwrap()
    }

    #[test]
    fn save_load_save_is_bit_identical() {
        use candle_core::Module;
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (VarMap::new(), VarMap::new());
        let (ma, mb) = (model(&a, 3), model(&b, 3));
        let p1 = dir.path().join("a.safetensors");
        save(&a, r#"{"hidden": 4}"#, &p1).unwrap();
        load(&b, &p1, Some(r#"{ "hidden": 4 }"#)).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 4), &Device::Cpu).unwrap();
        let (ya, yb) = (ma.forward(&x).unwrap(), mb.forward(&x).unwrap());
        assert_eq!(ya.to_vec2::<f32>().unwrap(), yb.to_vec2::<f32>().unwrap());
        let p2 = dir.path().join("b.safetensors");
        save(&b, r#"{"hidden": 4}"#, &p2).unwrap();
        assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
        assert_eq!(read_config(&p1).unwrap(), r#"{"hidden": 4}"#);
    }

    #[test]
    fn bad_checkpoints_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let a = VarMap::new();
        model(&a, 3);
        let p = dir.path().join("a.safetensors");
        save(&a, r#"{"hidden": 4, "heads": 2}"#, &p).unwrap();
        // another shape
        let b = VarMap::new();
        model(&b, 5);
        let e = load(&b, &p, None).unwrap_err().to_string();
        assert!(
            e.contains("head.bias")
                && e.contains("[3]")
                && e.contains("[5]")
                && e.contains("a.safetensors"),
            "{e}"
        );
        // a tensor the file lacks
        let c = VarMap::new();
        model(&c, 3);
        let vb = VarBuilder::from_varmap(&c, DType::F32, &Device::Cpu);
        linear(2, 2, vb.pp("extra")).unwrap();
        let e = load(&c, &p, None).unwrap_err().to_string();
        assert!(e.contains("extra.bias") && e.contains("missing"), "{e}");
        // another config
        let e = load(&a, &p, Some(r#"{"hidden": 8, "heads": 2}"#))
            .unwrap_err()
            .to_string();
        assert!(e.contains("`hidden`") && e.contains('8'), "{e}");
    }

    #[test]
    fn switches_named_in_ignore_may_differ_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let a = VarMap::new();
        model(&a, 3);
        let p = dir.path().join("a.safetensors");
        save(&a, r#"{"model": {"hidden": 4, "gah_use": "off"}}"#, &p).unwrap();
        let other =
            r#"{"model": {"hidden": 4, "gah_use": "eval_only", "ablation": {"mgaf": false}}}"#;
        let e = load(&a, &p, Some(other)).unwrap_err().to_string();
        assert!(e.contains("`model.ablation`"), "{e}");
        let e = load_matching(&a, &p, Some(other), &["model.ablation"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`model.gah_use`"), "{e}");
        load_matching(&a, &p, Some(other), &["model.ablation", "model.gah_use"]).unwrap();
        let e = load_matching(
            &a,
            &p,
            Some(r#"{"model": {"hidden": 8, "gah_use": "off"}}"#),
            &["model.ablation", "model.gah_use"],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("`model.hidden`"), "{e}");
    }

    #[test]
    fn a_compact_checkpoint_omits_what_it_says_and_stores_f16() {
        let dir = tempfile::tempdir().unwrap();
        let a = VarMap::new();
        let vb = VarBuilder::from_varmap(&a, DType::F32, &Device::Cpu);
        linear(4, 3, vb.pp("head")).unwrap();
        linear(4, 2, vb.pp("text")).unwrap();
        let p = dir.path().join("c.safetensors");
        save_compact(&a, &["text.".to_string()], "{}", &p).unwrap();
        let b = VarMap::new();
        let vb = VarBuilder::from_varmap(&b, DType::F32, &Device::Cpu);
        linear(4, 3, vb.pp("head")).unwrap();
        let text_b = linear(4, 2, vb.pp("text")).unwrap();
        let before = text_b.weight().to_vec2::<f32>().unwrap();
        load(&b, &p, Some("{}")).unwrap();
        // the omitted part keeps what it had; the rest is the f16 rounding of the original
        assert_eq!(text_b.weight().to_vec2::<f32>().unwrap(), before);
        let get = |m: &VarMap| {
            m.data().lock().unwrap()["head.weight"]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        for (x, y) in get(&a).iter().zip(get(&b)) {
            assert_eq!(half::f16::from_f32(*x).to_f32(), y);
        }
        let bytes = std::fs::read(&p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert!(st.tensor("text.weight").is_err());
    }

    /// Regression (issue 19): a checkpoint with flipped bits loaded silently.
    #[test]
    fn flipped_bits_in_the_tensors_are_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let a = VarMap::new();
        model(&a, 3);
        let p = dir.path().join("a.safetensors");
        save(&a, r#"{"hidden": 4}"#, &p).unwrap();
        let stored = read_metadata(&p, CHECKSUM_KEY).unwrap().unwrap();
        assert!(stored.starts_with("fnv1a64:"), "{stored}");
        load(&a, &p, None).unwrap();
        let good = std::fs::read(&p).unwrap();
        let header = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        // one bit of each tensor byte in turn (a sample), and the last byte
        for at in (header..good.len()).step_by(7).chain([good.len() - 1]) {
            let mut bad = good.clone();
            bad[at] ^= 0x10;
            std::fs::write(&p, &bad).unwrap();
            let e = load(&a, &p, None).unwrap_err().to_string();
            assert!(
                e.contains("a.safetensors") && e.contains("checksum") && e.contains(&stored),
                "byte {at}: {e}"
            );
            assert!(read_prefixed(&p, "head.").is_err());
        }
    }

    /// A checkpoint written before checksums existed still loads.
    #[test]
    fn a_checkpoint_without_a_checksum_loads() {
        let dir = tempfile::tempdir().unwrap();
        let a = VarMap::new();
        model(&a, 3);
        let p = dir.path().join("old.safetensors");
        let data: Vec<(String, Vec<usize>, Vec<u8>)> = a
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(n, v)| {
                let t = v.as_tensor();
                let vals = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let b = vals.iter().flat_map(|x| x.to_le_bytes()).collect();
                (n.clone(), t.dims().to_vec(), b)
            })
            .collect();
        let views: Vec<(String, TensorView)> = data
            .iter()
            .map(|(n, s, b)| {
                (
                    n.clone(),
                    TensorView::new(Dtype::F32, s.clone(), b).unwrap(),
                )
            })
            .collect();
        let meta = HashMap::from([(CONFIG_KEY.to_string(), "{}".to_string())]);
        std::fs::write(&p, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
        assert_eq!(read_metadata(&p, CHECKSUM_KEY).unwrap(), None);
        let b = VarMap::new();
        model(&b, 3);
        load(&b, &p, Some("{}")).unwrap();
    }

    /// `--init-only`: only the named prefixes are read; the rest keep their built values, and a
    /// prefix naming no variable is refused.
    #[test]
    fn init_only_reads_the_named_prefixes_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let a = VarMap::new();
        let vb = VarBuilder::from_varmap(&a, DType::F32, &Device::Cpu);
        linear(4, 3, vb.pp("waypoint")).unwrap();
        linear(4, 3, vb.pp("policy")).unwrap();
        let p = dir.path().join("a.safetensors");
        save(&a, "{}", &p).unwrap();
        let b = VarMap::new();
        let vb = VarBuilder::from_varmap(&b, DType::F32, &Device::Cpu);
        linear(4, 3, vb.pp("waypoint")).unwrap();
        linear(4, 3, vb.pp("policy")).unwrap();
        let get = |vm: &VarMap, n: &str| {
            vm.data().lock().unwrap()[n]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let fresh = get(&b, "policy.weight");
        load_starting(&b, &p, Some("{}"), &[], &[], &["waypoint.".into()]).unwrap();
        assert_eq!(get(&b, "waypoint.weight"), get(&a, "waypoint.weight"));
        assert_eq!(get(&b, "waypoint.bias"), get(&a, "waypoint.bias"));
        assert_eq!(get(&b, "policy.weight"), fresh);
        assert_ne!(get(&b, "policy.weight"), get(&a, "policy.weight"));
        let e = load_starting(&b, &p, Some("{}"), &[], &[], &["nothing.".into()]).unwrap_err();
        assert!(
            e.to_string().contains("`nothing.` names no variable"),
            "{e}"
        );
    }
}
