//! Atomic file writes (a temporary file in the same directory, then a rename) and the clean-up
//! of the temporary files a killed process left: what every run directory, cache and data file
//! of the project is written with.

use std::path::Path;

use crate::error::{Result, SceneError};

/// Writes bytes to `path` through a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| SceneError::io(dir, e))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| SceneError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| SceneError::io(path, e))
}

/// Removes the temporary files that [`write_atomic`] left in `dir` when a process was killed
/// between writing and renaming (`.NAME.tmpPID`, e.g. a 32 MB `.checkpoint.safetensors.tmp…`):
/// those of processes no longer running (Linux: no `/proc/PID`), never this process's. Returns
/// how many it removed; a missing `dir` removes none.
pub fn remove_stale_temps(dir: &Path) -> Result<usize> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(0);
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix('.')
            .and_then(|n| n.rsplit_once(".tmp"))
            .and_then(|(_, pid)| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists() {
            continue;
        }
        std::fs::remove_file(e.path()).map_err(|err| SceneError::io(e.path(), err))?;
        removed += 1;
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_temporary_files_of_dead_processes_are_removed_and_nothing_else() {
        let d = tempfile::tempdir().unwrap();
        let own = format!(".b.png.tmp{}", std::process::id());
        // pid_max on Linux is at most 2^22: this process cannot exist
        for n in [
            ".checkpoint.safetensors.tmp99999999",
            own.as_str(),
            "keep.txt",
            ".tmpx",
            ".a.tmp",
        ] {
            std::fs::write(d.path().join(n), b"x").unwrap();
        }
        assert_eq!(remove_stale_temps(d.path()).unwrap(), 1);
        assert!(!d
            .path()
            .join(".checkpoint.safetensors.tmp99999999")
            .exists());
        for n in [own.as_str(), "keep.txt", ".tmpx", ".a.tmp"] {
            assert!(d.path().join(n).exists(), "{n}");
        }
        assert_eq!(remove_stale_temps(&d.path().join("none")).unwrap(), 0);
    }
}
