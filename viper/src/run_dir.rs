//! The files of a training run's folder, named in one place: what `train`
//! writes, `--resume` reads back, and the report and the quickstart look for.

use std::path::{Path, PathBuf};

/// A run folder.
#[derive(Clone, Debug)]
pub struct RunDir(PathBuf);

impl RunDir {
    pub fn new(path: impl Into<PathBuf>) -> RunDir {
        RunDir(path.into())
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
    /// The config the run trains with (written when it starts or resumes).
    pub fn config(&self) -> PathBuf {
        self.0.join("config.toml")
    }
    /// One row per step: loss terms, learning rate, α, speed.
    pub fn train_log(&self) -> PathBuf {
        self.0.join("train_log.csv")
    }
    /// One row per epoch and validation set.
    pub fn val_log(&self) -> PathBuf {
        self.0.join("val_log.csv")
    }
    /// The weights after the last epoch.
    pub fn final_weights(&self) -> PathBuf {
        self.0.join("model.safetensors")
    }
    /// The picture of the two logs.
    pub fn curves(&self) -> PathBuf {
        self.0.join("training_curves.png")
    }
    pub fn checkpoint_dir(&self) -> PathBuf {
        self.0.join("checkpoints")
    }
    /// Weights, optimiser state and epoch after epoch `epoch` (from 0).
    pub fn checkpoint(&self, epoch: usize) -> PathBuf {
        self.checkpoint_dir()
            .join(format!("epoch_{epoch:03}.safetensors"))
    }
    /// Every checkpoint of the run and its epoch, newest first.
    pub fn checkpoints(&self) -> Vec<(usize, PathBuf)> {
        let Ok(rd) = std::fs::read_dir(self.checkpoint_dir()) else {
            return Vec::new();
        };
        let mut v: Vec<(usize, PathBuf)> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let n = e.file_name().to_string_lossy().to_string();
                let k = n
                    .strip_prefix("epoch_")?
                    .strip_suffix(".safetensors")?
                    .parse::<usize>()
                    .ok()?;
                Some((k, e.path()))
            })
            .collect();
        v.sort_by_key(|c| std::cmp::Reverse(c.0));
        v
    }
    /// The newest checkpoint and its epoch.
    pub fn latest_checkpoint(&self) -> Option<(usize, PathBuf)> {
        self.checkpoints().into_iter().next()
    }
}
