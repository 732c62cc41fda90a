//! The native on-disk form of a [`Recording`]: a directory with `tracks.parquet` (one row per
//! sample) and `recording.json` (site id, signal logs, signal mapping).
//!
//! This is what `bench generate` writes and what every later stage reads; it is lossless, so
//! `write_dir` then `read_dir` gives back the same recording.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{Array, Float64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};

use super::{AgentClass, ImportError, Location, Recording, Sample, SignalLog, SignalMapping, Track};

/// File holding the samples.
pub const TRACKS_FILE: &str = "tracks.parquet";
/// File holding everything but the samples.
pub const META_FILE: &str = "recording.json";

#[derive(Serialize, Deserialize)]
struct Meta {
    site_id: String,
    signals: Vec<SignalLog>,
    signal_mapping: SignalMapping,
}

fn tracks_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("track_id", DataType::Utf8, false),
        Field::new("class", DataType::Utf8, false),
        Field::new("t_s", DataType::Float64, false),
        Field::new("x_m", DataType::Float64, false),
        Field::new("y_m", DataType::Float64, false),
        Field::new("heading_rad", DataType::Float64, true),
        Field::new("speed_mps", DataType::Float64, true),
    ]))
}

/// Writes `recording` under `dir` (created if missing). Each file is written to a temporary
/// name and renamed into place, so a crash never leaves a half-written recording behind.
pub fn write_dir(recording: &Recording, dir: &Path) -> Result<(), ImportError> {
    let dir_name = dir.display().to_string();
    std::fs::create_dir_all(dir).map_err(|e| ImportError::unreadable(&dir_name, e))?;

    let meta =
        Meta { site_id: recording.site_id.clone(), signals: recording.signals.clone(), signal_mapping: recording.signal_mapping.clone() };
    let meta_json = serde_json::to_vec_pretty(&meta).expect("recording metadata serialises");
    write_atomically(&dir.join(META_FILE), |file| {
        use std::io::Write;
        file.write_all(&meta_json).map_err(|e| e.to_string())
    })?;

    write_tracks(&dir.join(TRACKS_FILE), &recording.tracks)
}

/// Writes `tracks` as a samples file in [`TRACKS_FILE`]'s layout at `path`, atomically.
pub fn write_tracks(path: &Path, tracks: &[Track]) -> Result<(), ImportError> {
    write_atomically(path, |file| {
        let props =
            WriterProperties::builder().set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("valid zstd level"))).build();
        let mut writer = ArrowWriter::try_new(file, tracks_schema(), Some(props)).map_err(|e| e.to_string())?;
        for chunk in tracks.chunks(2048) {
            let batch = tracks_batch(chunk).map_err(|e| e.to_string())?;
            writer.write(&batch).map_err(|e| e.to_string())?;
        }
        writer.close().map(|_| ()).map_err(|e| e.to_string())
    })
}

fn tracks_batch(tracks: &[Track]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let rows: usize = tracks.iter().map(|t| t.samples.len()).sum();
    let mut ids = Vec::with_capacity(rows);
    let mut classes = Vec::with_capacity(rows);
    let (mut t, mut x, mut y) = (Vec::with_capacity(rows), Vec::with_capacity(rows), Vec::with_capacity(rows));
    let (mut heading, mut speed) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    for track in tracks {
        for s in &track.samples {
            ids.push(track.id.as_str());
            classes.push(track.class.as_str());
            t.push(s.t_s);
            x.push(s.x_m);
            y.push(s.y_m);
            heading.push(s.heading_rad);
            speed.push(s.speed_mps);
        }
    }
    RecordBatch::try_new(
        tracks_schema(),
        vec![
            Arc::new(StringArray::from(ids)),
            Arc::new(StringArray::from(classes)),
            Arc::new(Float64Array::from(t)),
            Arc::new(Float64Array::from(x)),
            Arc::new(Float64Array::from(y)),
            Arc::new(Float64Array::from(heading)),
            Arc::new(Float64Array::from(speed)),
        ],
    )
}

/// Writes `path` atomically ([`crate::util::atomic`]).
pub fn write_atomically(path: &Path, write: impl FnOnce(&mut File) -> Result<(), String>) -> Result<(), ImportError> {
    let name = path.display().to_string();
    crate::util::atomic::replace_via_path(path, |tmp| {
        let mut file = File::create(tmp)?;
        write(&mut file).map_err(std::io::Error::other)
    })
    .map_err(|e| ImportError::unreadable(&name, e))
}

/// Reads a recording directory written by [`write_dir`], validating it as every importer does.
pub fn read_dir(dir: &Path) -> Result<Recording, ImportError> {
    let meta_path = dir.join(META_FILE);
    let meta_name = meta_path.display().to_string();
    let meta_bytes = std::fs::read(&meta_path).map_err(|e| ImportError::unreadable(&meta_name, e))?;
    let meta: Meta = serde_json::from_slice(&meta_bytes).map_err(|e| ImportError::invalid(Location::file(&meta_name), e.to_string()))?;

    let tracks_path = dir.join(TRACKS_FILE);
    let tracks = read_tracks(&tracks_path)?;
    let recording = Recording { site_id: meta.site_id, tracks, signals: meta.signals, signal_mapping: meta.signal_mapping };
    recording.validate(&tracks_path.display().to_string())?;
    Ok(recording)
}

/// Reads a samples file written by [`write_tracks`] (tracks in file order, not validated).
pub fn read_tracks(path: &Path) -> Result<Vec<Track>, ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.with_batch_size(65_536).build())
        .map_err(|e| ImportError::unreadable(&name, e))?;
    let mut tracks: Vec<Track> = Vec::new();
    let mut index: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    let mut row_base = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| ImportError::unreadable(&name, e))?;
        let col =
            |n: &str| batch.column_by_name(n).ok_or_else(|| ImportError::invalid(Location::file(&name), format!("missing column {n}")));
        let strings = |n: &str| -> Result<StringArray, ImportError> {
            col(n)?
                .as_any()
                .downcast_ref::<StringArray>()
                .cloned()
                .ok_or_else(|| ImportError::invalid(Location::file(&name), format!("column {n} is not text")))
        };
        let floats = |n: &str| -> Result<Float64Array, ImportError> {
            col(n)?
                .as_any()
                .downcast_ref::<Float64Array>()
                .cloned()
                .ok_or_else(|| ImportError::invalid(Location::file(&name), format!("column {n} is not float64")))
        };
        let (ids, classes) = (strings("track_id")?, strings("class")?);
        let (t, x, y) = (floats("t_s")?, floats("x_m")?, floats("y_m")?);
        let (heading, speed) = (floats("heading_rad")?, floats("speed_mps")?);
        let optional = |a: &Float64Array, i: usize| (!a.is_null(i)).then(|| a.value(i));
        for i in 0..batch.num_rows() {
            let id = ids.value(i);
            let class = AgentClass::parse(classes.value(i)).ok_or_else(|| {
                ImportError::invalid(Location::row(&name, id, row_base + i), format!("unknown class {:?}", classes.value(i)))
            })?;
            let slot = *index.entry(id.to_string()).or_insert_with(|| {
                tracks.push(Track { id: id.to_string(), class, samples: Vec::new() });
                tracks.len() - 1
            });
            tracks[slot].samples.push(Sample {
                t_s: t.value(i),
                x_m: x.value(i),
                y_m: y.value(i),
                heading_rad: optional(&heading, i),
                speed_mps: optional(&speed, i),
            });
        }
        row_base += batch.num_rows();
    }
    Ok(tracks)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{CanonicalSignal, SignalChange};

    #[test]
    fn directory_round_trip_is_lossless() {
        let recording = Recording {
            site_id: "s_test".into(),
            tracks: vec![
                Track {
                    id: "a".into(),
                    class: AgentClass::Car,
                    samples: vec![
                        Sample { t_s: 0.0, x_m: 1.0, y_m: 2.0, heading_rad: Some(0.5), speed_mps: Some(3.0) },
                        Sample { t_s: 0.1, x_m: 1.3, y_m: 2.0, heading_rad: None, speed_mps: None },
                    ],
                },
                Track {
                    id: "p".into(),
                    class: AgentClass::Pedestrian,
                    samples: vec![Sample { t_s: 0.2, x_m: -1.0, y_m: 0.0, heading_rad: None, speed_mps: Some(1.2) }],
                },
            ],
            signals: vec![SignalLog { group_id: "2".into(), changes: vec![SignalChange { t_s: 0.0, raw_state: "G".into() }] }],
            signal_mapping: SignalMapping::sumo_letters(),
        };
        let dir = tempfile::tempdir().unwrap();
        write_dir(&recording, dir.path()).unwrap();
        let back = read_dir(dir.path()).unwrap();
        assert_eq!(back, recording);
        assert_eq!(back.signal_at("2", 5.0), CanonicalSignal::ProtectedGreen);
    }
}
