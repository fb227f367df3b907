//! Embedding CPython: find the project's virtualenv without the user activating it, start the
//! interpreter once, make the virtualenv's packages importable (`site.addsitedir`, so `.pth`
//! files of editable installs work), and turn Python exceptions into [`SimError::Python`] with
//! the traceback.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use pyo3::prelude::*;
use pyo3::types::PyTracebackMethods;

use crate::error::{Result, SimError};

static VENV: OnceLock<std::result::Result<PathBuf, String>> = OnceLock::new();

fn is_venv(dir: &Path) -> bool {
    dir.join("pyvenv.cfg").is_file()
}

/// Where the project's virtualenv is: `$STBOOSTER_VENV`, an activated `$VIRTUAL_ENV`, a `.venv`
/// beside the executable or one of its parents, beside the working directory or one of its
/// parents, or the repository this crate was built from.
pub fn find_venv() -> Result<PathBuf> {
    let mut searched = vec![];
    for var in ["STBOOSTER_VENV", "VIRTUAL_ENV"] {
        if let Some(v) = std::env::var_os(var) {
            let p = PathBuf::from(v);
            if is_venv(&p) {
                return Ok(p);
            }
            searched.push(p);
        }
    }
    let mut roots: Vec<PathBuf> = vec![];
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().map(Path::to_path_buf));
    }
    roots.extend(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .map(Path::to_path_buf),
    );
    for r in roots {
        let cand = r.join(".venv");
        if is_venv(&cand) {
            return Ok(cand);
        }
        searched.push(cand);
    }
    searched.dedup();
    Err(SimError::NoVirtualenv { searched })
}

fn venv_version(venv: &Path) -> Option<String> {
    let cfg = std::fs::read_to_string(venv.join("pyvenv.cfg")).ok()?;
    cfg.lines().find_map(|l| {
        let (k, v) = l.split_once('=')?;
        let k = k.trim();
        (k == "version" || k == "version_info").then(|| v.trim().to_string())
    })
}

fn init_inner() -> std::result::Result<PathBuf, String> {
    let venv = find_venv().map_err(|e| e.to_string())?;
    Python::initialize();
    Python::attach(|py| -> std::result::Result<(), String> {
        let sys = py.import("sys").map_err(|e| e.to_string())?;
        let vi: (u32, u32) = sys
            .getattr("version_info")
            .and_then(|v| {
                v.get_item(0)
                    .and_then(|a| Ok((a.extract::<u32>()?, v.get_item(1)?.extract::<u32>()?)))
            })
            .map_err(|e| e.to_string())?;
        let linked = format!("{}.{}", vi.0, vi.1);
        let vv = venv_version(&venv).unwrap_or_default();
        let vv_mm: String = vv.split('.').take(2).collect::<Vec<_>>().join(".");
        if vv_mm != linked {
            return Err(SimError::PythonMismatch {
                venv: venv.clone(),
                venv_version: vv,
                linked,
            }
            .to_string());
        }
        let site_packages = venv
            .join("lib")
            .join(format!("python{linked}"))
            .join("site-packages");
        py.import("site")
            .and_then(|site| {
                site.call_method1("addsitedir", (site_packages.to_string_lossy().to_string(),))
            })
            .map_err(|e| e.to_string())?;
        Ok(())
    })?;
    tracing::debug!(venv = %venv.display(), "embedded Python initialised");
    Ok(venv)
}

/// Starts the embedded interpreter once (later calls return the same result).
pub fn init() -> Result<PathBuf> {
    VENV.get_or_init(init_inner)
        .clone()
        .map_err(|message| SimError::Python {
            call: "initialise the embedded Python".into(),
            kind: "InitError".into(),
            message,
            traceback: String::new(),
        })
}

/// Converts a Python exception into a typed error carrying its traceback.
pub fn py_err(py: Python<'_>, call: &str, e: PyErr) -> SimError {
    let kind = e
        .get_type(py)
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "Exception".into());
    let message = e.value(py).to_string();
    let traceback = e
        .traceback(py)
        .and_then(|t| t.format().ok())
        .unwrap_or_default();
    SimError::Python {
        call: call.to_string(),
        kind,
        message,
        traceback,
    }
}
