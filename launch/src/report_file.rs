//! A run's `report.json` as the launcher amends it after the monitor wrote it: read it as a
//! JSON object, add a key, write it back whole (atomically).

use std::path::Path;

use anyhow::{Context, Result};

/// `dir/report.json` as a JSON object; `None` when there is none (the monitor wrote none).
pub fn read(dir: &Path) -> Result<Option<serde_json::Value>> {
    let path = dir.join("report.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let report: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if !report.is_object() {
        anyhow::bail!("{}: not a JSON object", path.display());
    }
    Ok(Some(report))
}

/// Sets `key` of `report` (as [`read`] gave it) to `value` and writes it to
/// `dir/report.json`.
pub fn insert(
    dir: &Path,
    mut report: serde_json::Value,
    key: &str,
    value: serde_json::Value,
) -> Result<()> {
    let path = dir.join("report.json");
    let Some(obj) = report.as_object_mut() else {
        anyhow::bail!("{}: not a JSON object", path.display());
    };
    obj.insert(key.into(), value);
    nmpc_node::outputs::write_atomically(&path, |w| {
        serde_json::to_writer_pretty(&mut *w, &report).map_err(std::io::Error::other)?;
        std::io::Write::write_all(w, b"\n")
    })?;
    Ok(())
}
