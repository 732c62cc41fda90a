//! Atomic file replacement: the new content is written to a temporary file beside the target
//! (same directory, so the rename never crosses a file system), flushed to disk, and renamed
//! over the target. A reader, or a process that crashed mid-write, sees the old file or the new
//! one, never a part; a failed write removes its temporary file.
//!
//! Content known in one go is written by [`replace_bytes`], [`replace_with`] or
//! [`replace_via_path`]; content that arrives piece by piece in async code (an upload, a
//! download) goes into a [`StagedFile`], committed once it is whole.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// A temporary name beside `path`, unique to this process and call, that keeps its extension
/// (writers such as plotters choose the format by it): `.<stem>.tmp-<pid>-<rand>.<ext>`.
fn temporary_beside(path: &Path) -> PathBuf {
    let stem = path.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let ext = path.extension().map(|e| format!(".{}", e.to_string_lossy())).unwrap_or_default();
    path.with_file_name(format!(".{stem}.tmp-{}-{:08x}{ext}", std::process::id(), rand::random::<u32>()))
}

/// A temporary file beside a target ([`temporary_beside`]), removed when dropped unless it was
/// renamed into place: a failed or abandoned write leaves nothing behind.
struct Temporary {
    path: PathBuf,
    placed: bool,
}

impl Temporary {
    /// A fresh temporary name beside `target`, its parent directory created when missing.
    fn beside(target: &Path) -> io::Result<Temporary> {
        if let Some(dir) = target.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(Temporary { path: temporary_beside(target), placed: false })
    }

    /// Renames the (already synced) temporary over `target`.
    fn place(mut self, target: &Path) -> io::Result<()> {
        std::fs::rename(&self.path, target)?;
        self.placed = true;
        Ok(())
    }
}

impl Drop for Temporary {
    fn drop(&mut self) {
        if !self.placed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Replaces `path` with what `write` writes to the temporary path it is given (for writers that
/// take a path: safetensors, plotters). The parent directory is created when missing.
pub fn replace_via_path<E: From<io::Error>>(path: &Path, write: impl FnOnce(&Path) -> Result<(), E>) -> Result<(), E> {
    let tmp = Temporary::beside(path)?;
    write(&tmp.path)?;
    File::open(&tmp.path)?.sync_all()?;
    Ok(tmp.place(path)?)
}

/// Replaces `path` with what `write` streams into a buffered writer, so a large object is never
/// held in memory whole.
pub fn replace_with(path: &Path, write: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>) -> io::Result<()> {
    replace_via_path(path, |tmp| {
        let mut w = BufWriter::with_capacity(1 << 16, File::create(tmp)?);
        write(&mut w)?;
        w.flush()
    })
}

/// Replaces `path` with `bytes`.
pub fn replace_bytes(path: &Path, bytes: &[u8]) -> io::Result<()> {
    replace_with(path, |w| w.write_all(bytes))
}

/// A file written piece by piece from async code (a streamed upload or download) into a
/// temporary beside its target, so that its size costs disk, not memory. It takes the target's
/// place only when committed (flushed, fsynced, renamed); dropped before that — a failed write,
/// a body over its limit, a cancelled request — its temporary is removed and the target is
/// left as it was.
pub struct StagedFile {
    file: tokio::fs::File,
    tmp: Temporary,
    target: PathBuf,
}

impl StagedFile {
    /// Starts the file that is to replace `target`; the parent directory is created when missing.
    pub async fn create(target: &Path) -> io::Result<StagedFile> {
        let tmp = Temporary::beside(target)?;
        let file = tokio::fs::File::create(&tmp.path).await?;
        Ok(StagedFile { file, tmp, target: target.to_path_buf() })
    }

    /// Appends `bytes`.
    pub async fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        use tokio::io::AsyncWriteExt;
        self.file.write_all(bytes).await
    }

    /// Puts the whole file in place of the target given to [`StagedFile::create`].
    pub async fn commit(self) -> io::Result<()> {
        let target = self.target.clone();
        self.commit_as(&target).await
    }

    /// Puts the whole file in place under `target` instead, a name chosen once the content is
    /// known (a format sniffed from its first bytes); `target` must be on the same file system,
    /// best in the same directory.
    pub async fn commit_as(mut self, target: &Path) -> io::Result<()> {
        use tokio::io::AsyncWriteExt;
        self.file.flush().await?;
        self.file.sync_all().await?;
        self.tmp.place(target)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_keeps_the_old_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("phaseshift-atomic-{}", std::process::id()));
        let path = dir.join("sub").join("file.json");
        replace_bytes(&path, b"old").unwrap();
        let failed = replace_with(&path, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("interrupted"))
        });
        assert!(failed.is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        replace_bytes(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        let left: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, ["file.json"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_staged_file_is_in_place_only_once_committed_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("sub").join("object.bin");
        let listing = || -> Vec<String> {
            let mut names: Vec<String> = std::fs::read_dir(target.parent().unwrap())
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            names.sort();
            names
        };
        let runtime = tokio::runtime::Builder::new_current_thread().build().unwrap();
        runtime.block_on(async {
            // Committed: the pieces, in order, under the target; nothing else beside it.
            let mut staged = StagedFile::create(&target).await.unwrap();
            staged.write_all(b"first ").await.unwrap();
            assert!(!target.exists(), "not in place before the commit");
            staged.write_all(b"second").await.unwrap();
            staged.commit().await.unwrap();
            assert_eq!(std::fs::read(&target).unwrap(), b"first second");
            assert_eq!(listing(), ["object.bin"]);
            // Dropped half-written: the old content stays and the temporary is gone.
            let mut abandoned = StagedFile::create(&target).await.unwrap();
            abandoned.write_all(b"half").await.unwrap();
            assert_eq!(listing().len(), 2, "the temporary lies beside the target while written");
            drop(abandoned);
            assert_eq!(std::fs::read(&target).unwrap(), b"first second");
            assert_eq!(listing(), ["object.bin"]);
            // Committed under a name chosen after writing.
            let mut renamed = StagedFile::create(&target).await.unwrap();
            renamed.write_all(b"PAR1").await.unwrap();
            renamed.commit_as(&target.with_extension("parquet")).await.unwrap();
            assert_eq!(std::fs::read(target.with_extension("parquet")).unwrap(), b"PAR1");
            assert_eq!(listing(), ["object.bin", "object.parquet"]);
        });
    }

    #[test]
    fn the_temporary_keeps_the_extension_a_writer_may_choose_its_format_by() {
        let tmp = temporary_beside(Path::new("/reports/heatmap.png"));
        assert_eq!((tmp.parent(), tmp.extension()), (Some(Path::new("/reports")), Some("png".as_ref())));
        assert!(tmp.file_name().unwrap().to_string_lossy().starts_with(".heatmap.tmp-"));
    }
}
