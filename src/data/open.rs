//! `Dataset::open`: the dispatch to the readers by layout. Its own module, so that the shared types
//! (`dataset`) do not import the readers that import them.

use std::path::Path;

use super::dataset::{Dataset, DatasetKind, DatasetOptions};
use super::{seven_scenes, tum};
use crate::Result;

impl Dataset {
    /// Opens a dataset of the given layout.
    pub fn open(kind: DatasetKind, root: &Path, options: &DatasetOptions) -> Result<Dataset> {
        match kind {
            DatasetKind::Tum => tum::open(root, options),
            DatasetKind::SevenScenes => seven_scenes::open(root, options),
        }
    }
}
