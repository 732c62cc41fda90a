//! A fine-tune's resumable run, mirrored in the object store while the registry is shared
//! (PostgreSQL), so that the replica taking over a job whose replica died resumes it from the last
//! completed epoch instead of starting again.
//!
//! After each completed epoch the job directory's files (the recorded backbone and the run's
//! state, weights and optimiser moments) are copied to `runs/<job>/epoch-<e>/…`, then the
//! manifest `runs/<job>/latest` is pointed at them, then the previous epoch's copy is deleted: a
//! crash mid-copy leaves the previous manifest and its files intact.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::registry::{BlobStore, RegistryError, write_file_atomically};

/// The manifest `runs/<job>/latest`: which epoch's copy is complete and its files.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Manifest {
    epoch: usize,
    /// Paths relative to the job directory.
    files: Vec<String>,
}

/// The mirror of one job's run.
#[derive(Debug, Clone)]
pub struct RunMirror {
    blobs: BlobStore,
    prefix: String,
    job_dir: PathBuf,
    current: Option<Manifest>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> RegistryError {
    RegistryError::Io { path: path.display().to_string(), message: e.to_string() }
}

impl RunMirror {
    /// The mirror of job `job_id`, whose local directory is `job_dir`.
    pub fn new(blobs: BlobStore, job_id: &str, job_dir: &Path) -> RunMirror {
        RunMirror { blobs, prefix: format!("runs/{job_id}"), job_dir: job_dir.to_path_buf(), current: None }
    }

    fn key(&self, epoch: usize, rel: &str) -> String {
        format!("{}/epoch-{epoch}/{rel}", self.prefix)
    }

    /// When this replica has no run of the job, fetches the mirrored one into the job directory.
    /// Returns the epoch restored.
    pub async fn restore(&mut self) -> Result<Option<usize>, RegistryError> {
        if self.job_dir.join("run/state.json").exists() {
            return Ok(None);
        }
        let Some(bytes) = self.blobs.get_optional(&format!("{}/latest", self.prefix)).await? else { return Ok(None) };
        let manifest: Manifest =
            serde_json::from_slice(&bytes).map_err(|e| RegistryError::Corrupt(format!("{}/latest: {e}", self.prefix)))?;
        for rel in &manifest.files {
            let bytes = self.blobs.get(&self.key(manifest.epoch, rel)).await?;
            write_file_atomically(&self.job_dir.join(rel), &bytes)?;
        }
        let epoch = manifest.epoch;
        self.current = Some(manifest);
        Ok(Some(epoch))
    }

    /// Copies the job directory as it stands after completed epoch `epoch`, then makes it the
    /// mirrored run and drops the copy it replaces.
    pub async fn save(&mut self, epoch: usize) -> Result<(), RegistryError> {
        let mut files = Vec::new();
        if self.job_dir.join("backbone").exists() {
            files.push("backbone".to_string());
        }
        let run = self.job_dir.join("run");
        for entry in std::fs::read_dir(&run).map_err(|e| io(&run, e))? {
            let name = entry.map_err(|e| io(&run, e))?.file_name().to_string_lossy().into_owned();
            // Temporaries of an atomic write are not part of the run.
            if !name.starts_with('.') && !name.ends_with(".tmp") {
                files.push(format!("run/{name}"));
            }
        }
        files.sort();
        for rel in &files {
            let path = self.job_dir.join(rel);
            let bytes = std::fs::read(&path).map_err(|e| io(&path, e))?;
            self.blobs.put(&self.key(epoch, rel), bytes).await?;
        }
        let manifest = Manifest { epoch, files };
        let text = serde_json::to_vec(&manifest).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        self.blobs.put(&format!("{}/latest", self.prefix), text).await?;
        if let Some(old) = self.current.replace(manifest) {
            self.delete_copy(&old).await?;
        }
        Ok(())
    }

    /// Deletes the mirror (the job ended).
    pub async fn remove(&mut self) -> Result<(), RegistryError> {
        if self.current.is_none()
            && let Some(bytes) = self.blobs.get_optional(&format!("{}/latest", self.prefix)).await?
        {
            self.current = serde_json::from_slice(&bytes).ok();
        }
        self.blobs.delete(&format!("{}/latest", self.prefix)).await?;
        if let Some(old) = self.current.take() {
            self.delete_copy(&old).await?;
        }
        Ok(())
    }

    async fn delete_copy(&self, manifest: &Manifest) -> Result<(), RegistryError> {
        if self.current.as_ref().is_some_and(|c| c.epoch == manifest.epoch) {
            return Ok(());
        }
        for rel in &manifest.files {
            self.blobs.delete(&self.key(manifest.epoch, rel)).await?;
        }
        Ok(())
    }
}
