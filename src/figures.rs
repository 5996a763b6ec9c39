//! Figures (SVG) and the data behind them.
use std::path::{Path, PathBuf};

pub fn fig5(_data: &Path) -> anyhow::Result<Vec<PathBuf>> {
    anyhow::bail!("not yet")
}
