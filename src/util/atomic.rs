//! Atomic file replacement: the new content is written to a temporary file beside the target
//! (same directory, so the rename never crosses a file system), flushed to disk, and renamed
//! over the target. A reader, or a process that crashed mid-write, sees the old file or the new
//! one, never a part; a failed write removes its temporary file.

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

/// Replaces `path` with what `write` writes to the temporary path it is given (for writers that
/// take a path: safetensors, plotters). The parent directory is created when missing.
pub fn replace_via_path<E: From<io::Error>>(path: &Path, write: impl FnOnce(&Path) -> Result<(), E>) -> Result<(), E> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = temporary_beside(path);
    let result = write(&tmp).and_then(|()| Ok(File::open(&tmp)?.sync_all()?)).and_then(|()| Ok(std::fs::rename(&tmp, path)?));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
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
    fn the_temporary_keeps_the_extension_a_writer_may_choose_its_format_by() {
        let tmp = temporary_beside(Path::new("/reports/heatmap.png"));
        assert_eq!((tmp.parent(), tmp.extension()), (Some(Path::new("/reports")), Some("png".as_ref())));
        assert!(tmp.file_name().unwrap().to_string_lossy().starts_with(".heatmap.tmp-"));
    }
}
