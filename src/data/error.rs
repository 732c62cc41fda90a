//! The one error every importer returns: what went wrong and exactly where.

use std::fmt;

/// Where in a source a problem was found: the file (or `request`), and when known the track
/// (or signal group) and the row — the 0-based index within that track, or the file's data row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    /// The file path, or a name such as `request` for data that came over the API.
    pub source: String,
    /// The track or signal-group id, when the problem belongs to one.
    pub track: Option<String>,
    /// The row: a data-row number in the file, or a sample index within the track.
    pub row: Option<usize>,
}

impl Location {
    /// The whole source.
    pub fn file(source: &str) -> Self {
        Location { source: source.to_string(), track: None, row: None }
    }

    /// One track (or signal group) of a source.
    pub fn track(source: &str, track: &str) -> Self {
        Location { source: source.to_string(), track: Some(track.to_string()), row: None }
    }

    /// One row of one track.
    pub fn row(source: &str, track: &str, row: usize) -> Self {
        Location { source: source.to_string(), track: Some(track.to_string()), row: Some(row) }
    }

    /// A row of a file whose track is not (yet) known.
    pub fn file_row(source: &str, row: usize) -> Self {
        Location { source: source.to_string(), track: None, row: Some(row) }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.source)?;
        if let Some(track) = &self.track {
            write!(f, ", track {track}")?;
        }
        if let Some(row) = self.row {
            write!(f, ", row {row}")?;
        }
        Ok(())
    }
}

/// An import failure; its message always names the file, and the track and row when known.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The source could not be opened or read.
    #[error("{at}: cannot read: {message}")]
    Unreadable { at: Location, message: String },
    /// The source was read but its content breaks a rule (NaN, non-increasing time, duplicate
    /// id, unknown class, missing column ...).
    #[error("{at}: {message}")]
    Invalid { at: Location, message: String },
}

impl ImportError {
    /// A content error at `at`.
    pub fn invalid(at: Location, message: impl Into<String>) -> Self {
        ImportError::Invalid { at, message: message.into() }
    }

    /// A read error for `path`.
    pub fn unreadable(path: &str, err: impl fmt::Display) -> Self {
        ImportError::Unreadable { at: Location::file(path), message: err.to_string() }
    }

    /// Where the error happened.
    pub fn location(&self) -> &Location {
        match self {
            ImportError::Unreadable { at, .. } | ImportError::Invalid { at, .. } => at,
        }
    }
}
