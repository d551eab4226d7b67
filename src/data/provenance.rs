//! Where training data came from, so that training can refuse data that shares a source with its
//! validation or evaluation set (DEVELOPERS.md, "Synthetic scenes", "Provenance").
//!
//! A dataset folder may hold [`PROVENANCE_FILE`]: `{"derived_from": ["/abs/folder", ...]}`, the
//! folders whose content went into it. `codemapping synth` writes one per scene (its texture
//! folders: a rendered scene shows crops of those images). `make-training-data` copies the source
//! folder and this list into its `index.json` as `"provenance"`, and `weights_tools/train.py` checks
//! that no training source, direct or derived, is the validation source or a `--holdout` folder.
//! Paths are canonical (absolute, links resolved), so two spellings of one folder compare equal.

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Name of the provenance file in a dataset folder.
pub const PROVENANCE_FILE: &str = "provenance.json";

/// `path` made absolute with links resolved; the path as given if it does not exist.
pub fn canonical(path: &Path) -> PathBuf {
    path.canonicalize().unwrap_or_else(|_| path.to_path_buf())
}

/// Writes `folder/provenance.json` naming `derived_from` (canonicalised).
pub fn write_provenance(folder: &Path, derived_from: &[PathBuf]) -> Result<()> {
    let json = serde_json::json!({
        "derived_from": derived_from.iter().map(|p| canonical(p).display().to_string()).collect::<Vec<_>>(),
    });
    let path = folder.join(PROVENANCE_FILE);
    std::fs::write(&path, serde_json::to_string_pretty(&json).expect("JSON") + "\n").map_err(|e| Error::io(&path, e))
}

/// The folders `folder`'s content was derived from, as its provenance file lists them (empty when it
/// has none). A file that is not `{"derived_from": [strings]}` is an error naming it.
pub fn read_derived_from(folder: &Path) -> Result<Vec<String>> {
    let path = folder.join(PROVENANCE_FILE);
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let bad = |why: &str| Error::dataset(&path, format!("provenance file {why}; expected {{\"derived_from\": [\"/folder\", ...]}}"));
    let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(&format!("is not JSON ({e})")))?;
    let list = json.get("derived_from").and_then(|v| v.as_array()).ok_or_else(|| bad("has no \"derived_from\" list"))?;
    list.iter().map(|v| v.as_str().map(str::to_string).ok_or_else(|| bad("lists a non-string"))).collect()
}

/// The `"provenance"` object of a shard index made from `root`: its canonical path and what it was
/// derived from.
pub fn provenance_json(root: &Path) -> Result<serde_json::Value> {
    Ok(serde_json::json!({
        "source": canonical(root).display().to_string(),
        "derived_from": read_derived_from(root)?,
    }))
}
