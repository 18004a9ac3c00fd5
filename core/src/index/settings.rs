//! When a database gets a compact retrieval index and its shape (the area config's `[index]`), and
//! what the manifest records of one.

use serde::{Deserialize, Serialize};

use crate::Error;

/// When a database gets a compact retrieval index (written in the manifest as these words).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IndexBuild {
    /// When the database has at least `min_views` retrievable views.
    #[default]
    Auto,
    Always,
    Never,
}

/// When a database gets an index, and its shape (area config `[index]`, recorded in the manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexSettings {
    /// "auto" (when the database has at least `min_views` retrievable views), "always" or "never".
    pub build: IndexBuild,
    /// Dimensions after PCA-whitening (at most the global descriptor's).
    pub dims: usize,
    /// The size from which "auto" builds an index: below it the exact scan is fast enough.
    pub min_views: usize,
    /// Inverted lists (0 = about the square root of the views).
    pub nlist: usize,
}

impl Default for IndexSettings {
    fn default() -> Self {
        Self {
            build: IndexBuild::Auto,
            dims: 256,
            min_views: 10_000,
            nlist: 0,
        }
    }
}

impl IndexSettings {
    /// Checks the values (used when an area config is read).
    pub fn validate(&self) -> Result<(), Error> {
        if !(8..=4096).contains(&self.dims) {
            return Err(Error::Config(format!(
                "[index] dims = {}: use 8 to 4096",
                self.dims
            )));
        }
        Ok(())
    }

    /// Whether a database with `views` retrievable views gets an index.
    pub fn wanted(&self, views: usize) -> bool {
        match self.build {
            IndexBuild::Always => views > 0,
            IndexBuild::Never => false,
            IndexBuild::Auto => views >= self.min_views,
        }
    }
}

/// What an index holds (the manifest's record of `index.bin`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexLayout {
    pub dims: usize,
    pub nlist: usize,
    /// Indexed views (the retrievable ones).
    pub entries: usize,
    /// Lists searched per query by default.
    pub nprobe: usize,
}

/// Default lists probed: enough for recall@10 >= 0.95 of the exact scan of the codes on the
/// benchmark's clustered descriptors at 20 k - 2 M views (`bench-retrieval`).
pub fn default_nprobe(nlist: usize) -> usize {
    (nlist / 16).clamp(8, 256).min(nlist)
}
