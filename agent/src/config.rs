//! Typed configuration (TOML). Every table rejects unknown keys, naming the key and the file;
//! defaults live in one place ([`SimConfig::default`] and the presets in `configs/`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stbooster_simbridge::SimConfig;

/// A whole run's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// A one-line description of the preset.
    #[serde(default)]
    pub description: String,
    pub sim: SimConfig,
    pub model: crate::model::ModelConfig,
    pub encoders: crate::model::agent::EncodersConfig,
    /// The evaluation loop (`[eval]`; defaults: 15 decisions, 500 actions, predictor candidates).
    #[serde(default)]
    pub eval: crate::eval::run::EvalConfig,
    /// The robustness study's disturbances (`[disturb]`; all 0 by default).
    #[serde(default)]
    pub disturb: crate::eval::disturb::DisturbConfig,
    /// Training (`[train]`; defaults in [`crate::train::config`]).
    #[serde(default)]
    pub train: crate::train::config::TrainConfig,
}

/// A configuration error, naming the file and what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Invalid {
        path: PathBuf,
        #[source]
        source: Box<stbooster_simbridge::SimError>,
    },
}

impl Config {
    /// Reads and validates a config file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Config::parse(&text, path)
    }

    /// Parses and validates config text; `path` is used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let de = toml::Deserializer::new(text);
        let cfg: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            let inner = e.into_inner();
            let message = inner.message().to_string();
            let at = inner
                .span()
                .map(|s| {
                    let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
                    format!(" (line {line})")
                })
                .unwrap_or_default();
            ConfigError::Parse {
                path: path.to_path_buf(),
                message: if field == "." {
                    format!("{message}{at}")
                } else {
                    format!("field `{field}`: {message}{at}")
                },
            }
        })?;
        cfg.checked(path)
    }

    /// The checks every config passes after it is read: the simulator's, the model's, the
    /// encoders', training's and the disturbances'. Also for a config that was resolved
    /// elsewhere and sent whole (an evaluation worker's); `path` is used in messages.
    pub fn checked(self, path: &Path) -> Result<Config, ConfigError> {
        let cfg = self;
        cfg.sim.validate().map_err(|e| ConfigError::Invalid {
            path: path.to_path_buf(),
            source: Box::new(e),
        })?;
        let invalid = |message: String| ConfigError::Parse {
            path: path.to_path_buf(),
            message,
        };
        cfg.model.validate().map_err(invalid)?;
        cfg.encoders.validate().map_err(invalid)?;
        if cfg.model.depth_dim != cfg.encoders.depth.out_dim {
            return Err(invalid(format!(
                "`model.depth_dim` = {} must equal `encoders.depth.out_dim` = {} (the depth encoder's output is the model's depth feature)",
                cfg.model.depth_dim, cfg.encoders.depth.out_dim
            )));
        }
        if !cfg.eval.stop_margin.is_finite() {
            return Err(invalid(format!(
                "`eval.stop_margin` = {} must be a finite number (0 is the paper's rule)",
                cfg.eval.stop_margin
            )));
        }
        cfg.train.check().map_err(invalid)?;
        cfg.disturb.check().map_err(|e| invalid(e.to_string()))?;
        Ok(cfg)
    }
}

impl Config {
    /// The config at `path` (the CPU default when `None`) with `KEY=VALUE` overrides applied
    /// before it is validated: `model.ablation.expert=graph`, `train.pretrain.gahp=0`. A value
    /// is read as TOML (a number, a boolean, `"text"`, `[1, 2]`), else as a bare string.
    pub fn load_with(path: Option<&Path>, sets: &[String]) -> Result<Config, ConfigError> {
        let (text, path) = match path {
            Some(p) => (
                std::fs::read_to_string(p).map_err(|source| ConfigError::Io {
                    path: p.to_path_buf(),
                    source,
                })?,
                p.to_path_buf(),
            ),
            None => (
                CPU_DEFAULT_TOML.to_string(),
                PathBuf::from("configs/cpu.toml"),
            ),
        };
        if sets.is_empty() {
            return Config::parse(&text, &path);
        }
        let bad = |message: String| ConfigError::Parse {
            path: path.clone(),
            message,
        };
        let mut table: toml::Table = text.parse().map_err(|e| bad(format!("{e}")))?;
        for kv in sets {
            let (key, value) = kv
                .split_once('=')
                .ok_or_else(|| bad(format!("--set {kv}: expected KEY=VALUE")))?;
            let value = format!("v = {value}")
                .parse::<toml::Table>()
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.to_string()));
            let mut parts: Vec<&str> = key.trim().split('.').collect();
            let last = parts.pop().filter(|k| !k.is_empty());
            let mut node = &mut table;
            for p in parts {
                let entry = node
                    .entry(p.to_string())
                    .or_insert_with(|| toml::Value::Table(Default::default()));
                node = entry
                    .as_table_mut()
                    .ok_or_else(|| bad(format!("--set {kv}: `{p}` is not a table")))?;
            }
            let last = last.ok_or_else(|| bad(format!("--set {kv}: empty key")))?;
            node.insert(last.to_string(), value);
        }
        let text = toml::to_string(&table).map_err(|e| bad(format!("--set: {e}")))?;
        // messages name the file and say that --set edited it (line numbers are the edited text's)
        Config::parse(&text, Path::new(&format!("{} with --set", path.display())))
    }
}

/// The CPU default preset, compiled in so that it is found from any working directory.
pub const CPU_DEFAULT_TOML: &str = include_str!("../../configs/cpu.toml");

impl Config {
    /// The CPU default (`configs/cpu.toml`).
    pub fn cpu_default() -> Config {
        Config::parse(CPU_DEFAULT_TOML, Path::new("configs/cpu.toml"))
            .expect("configs/cpu.toml is validated by the test suite")
    }
}

/// The default data directory: `$STBOOSTER_DATA`, else `./data` when it holds a generated set,
/// else the `data/` of the repository the binary was built in or sits in.
pub fn default_data_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("STBOOSTER_DATA") {
        return PathBuf::from(d);
    }
    let has = |p: &Path| p.join("MANIFEST.json").is_file();
    let cwd = PathBuf::from("data");
    if has(&cwd) {
        return cwd;
    }
    if let Ok(exe) = std::env::current_exe() {
        for a in exe.ancestors().skip(1) {
            if has(&a.join("data")) {
                return a.join("data");
            }
        }
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("data");
    if has(&repo) {
        return repo;
    }
    cwd
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = include_str!("../../configs/tiny.toml");

    /// An evaluation worker receives the parent's resolved config as JSON: every preset, with
    /// overrides in every table, must come back equal, field for field and bit for bit.
    #[test]
    fn every_preset_survives_the_json_a_worker_receives() {
        let mut n = 0;
        for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../configs")).unwrap()
        {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let Ok(cfg) = Config::load(&path) else {
                continue; // a suite file (regress.toml) is not a config
            };
            let sets: Vec<String> = [
                "eval.seed=12345",
                "disturb.noise_level=0.1",
                "model.gah.delta=1.000000000000001e-4",
                "train.pretrain.splits=[\"train\", \"train_aug\"]",
                "train.pretrain.train_only=[\"mlm.\"]",
            ]
            .map(String::from)
            .to_vec();
            for c in [cfg, Config::load_with(Some(&path), &sets).unwrap()] {
                let json = serde_json::to_string(&c).unwrap();
                let back: Config = serde_json::from_str(&json).unwrap();
                let back = back.checked(Path::new("json")).unwrap();
                assert_eq!(back, c, "{}", path.display());
                assert_eq!(serde_json::to_string(&back).unwrap(), json);
            }
            n += 1;
        }
        assert!(n >= 3, "the presets were read ({n})");
    }

    #[test]
    fn set_overrides_nested_values_before_validation() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("c.toml");
        std::fs::write(&p, GOOD).unwrap();
        let sets = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let c = Config::load_with(
            Some(&p),
            &sets(&[
                "model.ablation.expert=graph",
                "model.ablation.mgaf=false",
                "train.pretrain.gahp=0",
                "model.gah_use=also_finetune",
            ]),
        )
        .unwrap();
        assert_eq!(
            c.model.ablation.expert,
            crate::model::policy::TrainedExpert::Graph
        );
        assert!(!c.model.ablation.mgaf);
        assert_eq!(c.train.pretrain.gahp, 0.0);
        assert_eq!(c.model.gah_use, crate::model::booster::GahUse::AlsoFinetune);
        // a wrong key or value is refused with the field's name, as in a file
        let e = Config::load_with(Some(&p), &sets(&["model.ablation.expret=graph"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("expret"), "{e}");
        let e = Config::load_with(Some(&p), &sets(&["model.ablation.expert=both"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.ablation.expert"), "{e}");
        let e = Config::load_with(Some(&p), &sets(&["model.hidden"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("KEY=VALUE"), "{e}");
        // a stop margin that is not a number would make every decision's logits NaN
        let c = Config::load_with(Some(&p), &sets(&["eval.stop_margin=0.5"])).unwrap();
        assert_eq!(c.eval.stop_margin, 0.5);
        for v in ["nan", "inf"] {
            let e = Config::load_with(Some(&p), &sets(&[&format!("eval.stop_margin={v}")]))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("`eval.stop_margin` = ") && e.contains("finite"),
                "{e}"
            );
        }
    }

    #[test]
    fn parses_a_good_config() {
        let c = Config::parse(GOOD, Path::new("good.toml")).unwrap();
        assert_eq!(c.sim.rgb_height, 32);
        assert_eq!(c.model.hidden, 32);
    }

    #[test]
    fn unknown_key_is_named() {
        let bad = GOOD.replace("rgb_width = 32", "rgb_width = 32\nrgb_hieght = 3");
        let err = Config::parse(&bad, Path::new("configs/bad.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("configs/bad.toml"), "{err}");
        assert!(err.contains("rgb_hieght"), "{err}");
        let top = format!("{GOOD}\n[modle]\nx = 1\n");
        let err = Config::parse(&top, Path::new("t.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("modle"), "{err}");
    }

    #[test]
    fn bad_value_is_named() {
        let bad = GOOD.replace("hfov_deg = 90.0", "hfov_deg = -3.0");
        let err = Config::parse(&bad, Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("sim.hfov_deg") && err.contains("-3"), "{err}");
        let bad = GOOD.replace("rgb_height = 32", "rgb_height = \"big\"");
        let err = Config::parse(&bad, Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("sim.rgb_height"), "{err}");
    }

    /// Regression (issue 19): `heads = 7` with `hidden = 32` (or 384) passed `validate` and
    /// panicked in the attention; `model.grid.cell_m = -1` was accepted everywhere. Every
    /// constraint between values is checked when a config is read, naming the field.
    #[test]
    fn constraints_between_values_are_checked_with_the_field_named() {
        let cases = [
            (
                "heads = 2\nffn = 64\nlayer_norm_eps",
                "heads = 7\nffn = 64\nlayer_norm_eps",
                "`model.hidden` = 32 must be divisible by `model.heads` = 7",
            ),
            ("cell_m = 1.0", "cell_m = -1.0", "`model.grid.cell_m` = -1"),
            ("cell_m = 1.0", "cell_m = 0.0", "`model.grid.cell_m` = 0"),
            (
                "layer_norm_eps = 1e-12",
                "layer_norm_eps = 0.0",
                "`model.layer_norm_eps` = 0",
            ),
            (
                "max_step_embeddings = 50",
                "max_step_embeddings = 0",
                "`model.max_step_embeddings` = 0",
            ),
            ("delta = 1e-5", "delta = -1.0", "`model.gah.delta` = -1"),
            ("rows = 11", "rows = 0", "`model.grid.rows` = 0"),
            ("out_dim = 128", "out_dim = 0", "`encoders.depth`"),
            (
                "out_dim = 128",
                "out_dim = 64",
                "`model.depth_dim` = 128 must equal `encoders.depth.out_dim` = 64",
            ),
            ("max_tokens = 80", "max_tokens = 0", "`encoders.text`"),
            (
                "layers = 2\n",
                "layers = 2\n\n[train.pretrain]\nlr = -0.5\n",
                "`train.pretrain.lr` = -0.5",
            ),
        ];
        for (from, to, want) in cases {
            assert!(GOOD.contains(from), "{from}");
            let bad = GOOD.replacen(from, to, 1);
            let err = Config::parse(&bad, Path::new("configs/bad.toml"))
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("configs/bad.toml") && err.contains(want),
                "{to}: {err}"
            );
        }
        // the same through --set, as the training commands apply it
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("c.toml");
        std::fs::write(&p, GOOD).unwrap();
        let err = Config::load_with(Some(&p), &["model.grid.cell_m=-1".to_string()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("`model.grid.cell_m` = -1"), "{err}");
        for preset in ["cpu", "paper", "tiny", "habitat"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join(format!("configs/{preset}.toml"));
            Config::load(&path).unwrap();
        }
    }
}
