//! Reading SUMO FCD parquet output (flat `vehicle_*` / `person_*` columns) into tracks.

use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, UInt32Type};
use arrow_array::{Array, ArrayRef};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::{ClassMap, FcdData, Kind, Row, TrackBuilder};
use crate::data::{ImportError, Location, Track};

/// A parquet column read as optional floats (float32 or float64).
enum FloatCol {
    F64(arrow_array::Float64Array),
    F32(arrow_array::Float32Array),
}

impl FloatCol {
    fn new(array: &ArrayRef) -> Option<Self> {
        match array.data_type() {
            DataType::Float64 => Some(FloatCol::F64(array.as_primitive::<Float64Type>().clone())),
            DataType::Float32 => Some(FloatCol::F32(array.as_primitive::<Float32Type>().clone())),
            _ => None,
        }
    }

    fn get(&self, i: usize) -> Option<f64> {
        match self {
            FloatCol::F64(a) => (!a.is_null(i)).then(|| a.value(i)),
            FloatCol::F32(a) => (!a.is_null(i)).then(|| a.value(i) as f64),
        }
    }
}

/// A parquet column read as optional strings (plain, large, view or dictionary-encoded).
pub(in crate::data) enum StrCol {
    Utf8(arrow_array::StringArray),
    Large(arrow_array::LargeStringArray),
    View(arrow_array::StringViewArray),
    DictI32(arrow_array::DictionaryArray<Int32Type>, arrow_array::StringArray),
    DictU32(arrow_array::DictionaryArray<UInt32Type>, arrow_array::StringArray),
}

impl StrCol {
    pub(in crate::data) fn new(array: &ArrayRef) -> Option<Self> {
        match array.data_type() {
            DataType::Utf8 => Some(StrCol::Utf8(array.as_string::<i32>().clone())),
            DataType::LargeUtf8 => Some(StrCol::Large(array.as_string::<i64>().clone())),
            DataType::Utf8View => Some(StrCol::View(array.as_string_view().clone())),
            DataType::Dictionary(key, value) if **value == DataType::Utf8 => match **key {
                DataType::Int32 => {
                    let d = array.as_dictionary::<Int32Type>().clone();
                    let v = d.values().as_string::<i32>().clone();
                    Some(StrCol::DictI32(d, v))
                }
                DataType::UInt32 => {
                    let d = array.as_dictionary::<UInt32Type>().clone();
                    let v = d.values().as_string::<i32>().clone();
                    Some(StrCol::DictU32(d, v))
                }
                _ => None,
            },
            _ => None,
        }
    }

    pub(in crate::data) fn get(&self, i: usize) -> Option<&str> {
        match self {
            StrCol::Utf8(a) => (!a.is_null(i)).then(|| a.value(i)),
            StrCol::Large(a) => (!a.is_null(i)).then(|| a.value(i)),
            StrCol::View(a) => (!a.is_null(i)).then(|| a.value(i)),
            StrCol::DictI32(d, v) => (!d.is_null(i)).then(|| v.value(d.keys().value(i) as usize)),
            StrCol::DictU32(d, v) => (!d.is_null(i)).then(|| v.value(d.keys().value(i) as usize)),
        }
    }
}

/// Reads SUMO FCD parquet into tracks.
pub fn read_fcd_parquet(path: &Path, classes: &ClassMap) -> Result<Vec<Track>, ImportError> {
    Ok(read_fcd_parquet_data(path, classes)?.tracks)
}

/// Reads SUMO FCD parquet into tracks plus the junction-internal lanes each track used.
pub fn read_fcd_parquet_data(path: &Path, classes: &ClassMap) -> Result<FcdData, ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ImportError::unreadable(&name, e))?;
    // SUMO names the flat columns after the first element it wrote: `vehicle_*` normally,
    // `person_*` when a person came first; either way every road user is in them.
    let schema = builder.parquet_schema();
    let names: Vec<String> = schema.columns().iter().map(|c| c.path().string()).collect();
    let prefix = ["vehicle", "person"].into_iter().find(|p| names.iter().any(|n| *n == format!("{p}_id"))).ok_or_else(|| {
        ImportError::invalid(Location::file(&name), "missing column vehicle_id (or person_id): is this SUMO FCD parquet output?")
    })?;
    let col_name = |field: &str| {
        if field == "timestep_time" { field.to_string() } else { format!("{prefix}_{field}") }
    };
    let wanted = ["timestep_time", "id", "x", "y", "angle", "type", "speed", "lane"].map(col_name);
    let mut leaves = Vec::new();
    for (i, n) in names.iter().enumerate() {
        if wanted.contains(n) {
            leaves.push(i);
        }
    }
    for r in &wanted[..6] {
        if !names.contains(r) {
            return Err(ImportError::invalid(Location::file(&name), format!("missing column {r} (is this SUMO FCD parquet output?)")));
        }
    }
    let mask = ProjectionMask::leaves(schema, leaves);
    let reader = builder.with_projection(mask).with_batch_size(65_536).build().map_err(|e| ImportError::unreadable(&name, e))?;
    let mut tracks = TrackBuilder::new(&name, classes);
    let mut row_base = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| ImportError::unreadable(&name, e))?;
        let col = |n: &str| batch.column_by_name(n);
        let float = |n: &str| -> Result<Option<FloatCol>, ImportError> {
            match col(n) {
                None => Ok(None),
                Some(a) => FloatCol::new(a)
                    .map(Some)
                    .ok_or_else(|| ImportError::invalid(Location::file(&name), format!("column {n} is not a float"))),
            }
        };
        let text = |n: &str| -> Result<Option<StrCol>, ImportError> {
            match col(n) {
                None => Ok(None),
                Some(a) => {
                    StrCol::new(a).map(Some).ok_or_else(|| ImportError::invalid(Location::file(&name), format!("column {n} is not text")))
                }
            }
        };
        let missing = |n: &str| ImportError::invalid(Location::file(&name), format!("missing column {n}"));
        let [c_t, c_id, c_x, c_y, c_angle, c_type, c_speed, c_lane] = &wanted;
        let t = float(c_t)?.ok_or_else(|| missing(c_t))?;
        let ids = text(c_id)?.ok_or_else(|| missing(c_id))?;
        let x = float(c_x)?.ok_or_else(|| missing(c_x))?;
        let y = float(c_y)?.ok_or_else(|| missing(c_y))?;
        let angle = float(c_angle)?.ok_or_else(|| missing(c_angle))?;
        let types = text(c_type)?.ok_or_else(|| missing(c_type))?;
        let speed = float(c_speed)?;
        let lane = text(c_lane)?;
        for i in 0..batch.num_rows() {
            let file_row = row_base + i;
            // A time step without road users is one row with a null id.
            let Some(id) = ids.get(i) else { continue };
            let at = || Location::row(&name, id, file_row);
            let need = |v: Option<f64>, what: &str| v.ok_or_else(|| ImportError::invalid(at(), format!("{what} is missing")));
            let row = Row {
                t: need(t.get(i), "time")?,
                id,
                x: need(x.get(i), "x")?,
                y: need(y.get(i), "y")?,
                angle: angle.get(i),
                speed: speed.as_ref().and_then(|s| s.get(i)),
                vtype: types.get(i).ok_or_else(|| ImportError::invalid(at(), "type is missing"))?,
                lane: lane.as_ref().and_then(|l| l.get(i)),
                kind: Kind::Unknown,
            };
            tracks.push(row, file_row)?;
        }
        row_base += batch.num_rows();
    }
    Ok(tracks.finish())
}
