//! The layer rule (ARCHITECTURE.md), checked: imports point down. Within the agent crate the
//! layers are, bottom up, `model` → `control` → `episode` → `eval` → `train` → the command line
//! (the binary: `main.rs` and `cli/`, which the library cannot name);
//! the model links neither Python nor the bridge (it takes the simulator's types from the
//! pyo3-free `stbooster-sim`), and the scenes crate knows no simulator. A test reads the sources
//! (their test modules aside) and names every import that points up.

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

    /// `(sources under this folder or file, what they must not name, why)`.
    const RULES: &[(&str, &[&str], &str)] = &[
        (
            "agent/src/model",
            &[
                "crate::control",
                "crate::episode",
                "crate::eval",
                "crate::train",
                "stbooster_simbridge",
                "pyo3",
                "numpy",
            ],
            "the model is the bottom layer: no loop, no training, no bridge",
        ),
        (
            "agent/src/control.rs",
            &[
                "crate::episode",
                "crate::eval",
                "crate::train",
                "stbooster_simbridge",
            ],
            "the controller sits under the episode driver",
        ),
        (
            "agent/src/episode.rs",
            &["crate::eval", "crate::train", "stbooster_simbridge"],
            "the episode driver sits under evaluation and training, over any Simulator",
        ),
        (
            "agent/src/eval",
            &["crate::train"],
            "evaluation sits under training (fine-tuning validates through it)",
        ),
        (
            "sim/src",
            &["pyo3", "numpy", "stbooster_simbridge"],
            "the simulator contract is pyo3-free",
        ),
        (
            "scenes/src",
            &[
                "pyo3",
                "numpy",
                "stbooster_sim",
                "stbooster_simbridge",
                "candle",
            ],
            "the scenes know nothing of simulators or models",
        ),
    ];

    fn repo() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    fn sources(p: &Path, out: &mut Vec<PathBuf>) {
        if p.is_file() {
            out.push(p.to_path_buf());
        } else if let Ok(rd) = std::fs::read_dir(p) {
            let mut entries: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
            entries.sort();
            for e in entries {
                if e.is_dir() || e.extension().is_some_and(|x| x == "rs") {
                    sources(&e, out);
                }
            }
        }
    }

    /// The code of a source file: its `#[cfg(test)]` module and its comments left out.
    fn code(text: &str) -> String {
        let body = text.split("#[cfg(test)]").next().unwrap_or("");
        body.lines()
            .map(|l| l.split("//").next().unwrap_or(""))
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// Every `(file:line, name)` of `files` that names one of `banned`.
    fn violations(files: &[PathBuf], banned: &[&str]) -> Vec<String> {
        let mut out = vec![];
        for f in files {
            let Ok(text) = std::fs::read_to_string(f) else {
                out.push(format!("{}: unreadable", f.display()));
                continue;
            };
            for (i, line) in code(&text).lines().enumerate() {
                for b in banned {
                    let hit = line.match_indices(b).any(|(at, _)| {
                        // whole path segments: `numpy` but not `numpy_like`
                        let end = line[at + b.len()..].chars().next();
                        let start = line[..at].chars().next_back();
                        !end.is_some_and(|c| c.is_alphanumeric() || c == '_')
                            && !start.is_some_and(|c| c.is_alphanumeric() || c == '_')
                    });
                    if hit {
                        out.push(format!("{}:{}: `{b}`", f.display(), i + 1));
                    }
                }
            }
        }
        out
    }

    #[test]
    fn imports_point_down_the_layers() {
        let mut all = vec![];
        for (root, banned, why) in RULES {
            let mut files = vec![];
            sources(&repo().join(root), &mut files);
            assert!(!files.is_empty(), "no sources under {root}");
            all.extend(
                violations(&files, banned)
                    .into_iter()
                    .map(|v| format!("{v} ({why})")),
            );
        }
        assert!(all.is_empty(), "imports that point up:\n{}", all.join("\n"));
    }

    #[test]
    fn the_check_finds_an_import_that_points_up() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("x.rs");
        std::fs::write(
            &f,
            "use crate::train::mlm;\n// crate::train in a comment\nuse numpy_like::X;\n#[cfg(test)]\nmod tests { use crate::eval; }\n",
        )
        .unwrap();
        let v = violations(&[f], &["crate::train", "crate::eval", "numpy"]);
        assert_eq!(v.len(), 1, "{v:?}");
        assert!(v[0].ends_with(":1: `crate::train`"), "{v:?}");
    }
}
