//! `multipart/form-data` site registration: SUMO (`format=sumo`: `fcd` parquet or XML, optional
//! `tls` state file, optional `classes` JSON of SUMO type id → class) or SinD (`format=sind`:
//! one or more `tracks` CSV files, optional `lights` CSV). Either may bring its signal states in
//! a standard form instead: a `signals` file with `signals_format` (`j2735_spat`, `atspm`,
//! `interaction_signals`) and an optional `signals_epoch` replace the recording's signal logs
//! and mapping (`data::signals`). The files are written to a private directory under
//! `uploads/`, read by the crate's importers on a blocking thread, and removed; the site keeps
//! the resulting recording in the JSON form.

use std::path::PathBuf;
use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Request};

use super::AppState;
use super::error::ApiError;
use crate::data::signals::{Epoch, SignalFormat};
use crate::data::sumo::ClassMap;
use crate::data::{AgentClass, Recording};

enum Format {
    Sumo,
    Sind,
}

/// The SUMO type ids mapped by default: the class names themselves and SUMO's default types.
fn default_classes() -> ClassMap {
    let mut m: ClassMap = AgentClass::ALL.iter().map(|c| (c.as_str().to_string(), *c)).collect();
    for (k, v) in [("DEFAULT_VEHTYPE", AgentClass::Car), ("DEFAULT_PEDTYPE", AgentClass::Pedestrian), ("ped", AgentClass::Pedestrian)] {
        m.insert(k.to_string(), v);
    }
    m
}

/// Reads the multipart form of `req` into a validated recording.
pub async fn recording_from_multipart(req: Request, state: &Arc<AppState>) -> Result<Recording, ApiError> {
    let mut form = Multipart::from_request(req, state)
        .await
        .map_err(|e| ApiError { field: Some("body".into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) })?;
    let dir = state.registry.dir().join("uploads").join(format!("form-{:016x}", rand::random::<u64>()));
    std::fs::create_dir_all(&dir).map_err(ApiError::internal)?;
    let result = read_form(&mut form, dir.clone()).await;
    let _ = std::fs::remove_dir_all(&dir);
    result
}

async fn read_form(form: &mut Multipart, dir: PathBuf) -> Result<Recording, ApiError> {
    let (mut site_id, mut format, mut classes) = (None, None, default_classes());
    let (mut fcd, mut tls, mut tracks, mut lights) = (None, None, Vec::new(), None);
    let (mut signals, mut signals_format, mut signals_epoch) = (None, None, None);
    let bad = |field: &str, e: &dyn std::fmt::Display| ApiError::invalid(field, e.to_string());
    while let Some(field) = form.next_field().await.map_err(|e| {
        ApiError { field: Some("body".into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) }
    })? {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().unwrap_or("").to_ascii_lowercase();
        let bytes = field.bytes().await.map_err(|e| bad(&name, &e))?;
        let text = || String::from_utf8(bytes.to_vec()).map(|s| s.trim().to_string()).map_err(|e| bad(&name, &e));
        match name.as_str() {
            "site_id" => site_id = Some(text()?),
            "format" => {
                format = Some(match text()?.as_str() {
                    "sumo" => Format::Sumo,
                    "sind" => Format::Sind,
                    other => return Err(ApiError::invalid("format", format!("unknown format {other:?} (sumo, sind)"))),
                })
            }
            "classes" => {
                let extra: std::collections::BTreeMap<String, String> = super::routes::parse_field(&bytes)?;
                for (k, v) in extra {
                    let class = AgentClass::parse(&v).ok_or_else(|| ApiError::invalid(format!("classes.{k}"), format!("unknown class {v:?}")))?;
                    classes.insert(k, class);
                }
            }
            "signals_format" => {
                signals_format = Some(SignalFormat::parse(&text()?).map_err(|e| ApiError::invalid("signals_format", e))?)
            }
            "signals_epoch" => signals_epoch = Some(Epoch::parse(&text()?).map_err(|e| ApiError::invalid("signals_epoch", e))?),
            "fcd" | "tls" | "tracks" | "lights" | "signals" => {
                let parquet = file_name.ends_with(".parquet") || bytes.starts_with(b"PAR1");
                let ext = match name.as_str() {
                    "fcd" if parquet => "parquet",
                    "fcd" | "tls" => "xml",
                    "signals" => "data",
                    _ => "csv",
                };
                let path = dir.join(format!("{name}-{}.{ext}", tracks.len()));
                std::fs::write(&path, &bytes).map_err(ApiError::internal)?;
                match name.as_str() {
                    "fcd" => fcd = Some(path),
                    "tls" => tls = Some(path),
                    "tracks" => tracks.push(path),
                    "signals" => signals = Some(path),
                    _ => lights = Some(path),
                }
            }
            other => return Err(ApiError::invalid(other, "unknown form field (site_id, format, classes, fcd, tls, tracks, lights, signals, signals_format, signals_epoch)")),
        }
    }
    let site_id = site_id.ok_or_else(|| ApiError::invalid("site_id", "missing"))?;
    if !crate::registry::valid_id(&site_id) {
        return Err(ApiError::invalid("site_id", "must be 1–64 characters of A-Z a-z 0-9 _ . -"));
    }
    let format = format.ok_or_else(|| ApiError::invalid("format", "missing (sumo or sind)"))?;
    let signals = match (signals, signals_format) {
        (Some(path), Some(format)) => Some((path, format, signals_epoch)),
        (None, None) if signals_epoch.is_none() => None,
        (Some(_), None) => return Err(ApiError::invalid("signals_format", "missing: the form of the signals file (j2735_spat, atspm, interaction_signals)")),
        (None, _) => return Err(ApiError::invalid("signals", "missing: signals_format and signals_epoch need a signals file")),
    };
    let imported = match format {
        Format::Sumo => {
            let fcd = fcd.ok_or_else(|| ApiError::invalid("fcd", "missing: the SUMO FCD file (parquet or XML)"))?;
            tokio::task::spawn_blocking(move || {
                crate::data::sumo::read_recording(&site_id, &fcd, tls.as_deref(), &classes).map_err(|e| ("fcd", e)).and_then(|r| with_signals(r, signals))
            })
            .await
        }
        Format::Sind => {
            if tracks.is_empty() {
                return Err(ApiError::invalid("tracks", "missing: at least one SinD track CSV"));
            }
            tokio::task::spawn_blocking(move || {
                crate::data::sind::read_recording(&site_id, &tracks, lights.as_deref()).map_err(|e| ("tracks", e)).and_then(|r| with_signals(r, signals))
            })
            .await
        }
    };
    let dir_text = dir.display().to_string();
    imported
        .map_err(ApiError::internal)?
        .map_err(|(field, e)| ApiError::invalid(field, e.to_string().replace(&dir_text, "upload")))
}

/// The recording with its signal logs and mapping replaced by those of the `signals` file, when
/// the form has one.
fn with_signals(mut recording: Recording, signals: Option<(PathBuf, SignalFormat, Option<Epoch>)>) -> Result<Recording, (&'static str, crate::data::ImportError)> {
    if let Some((path, format, epoch)) = signals {
        let import = crate::data::signals::read_signals(&path, format, epoch).map_err(|e| ("signals", e))?;
        import.apply_to(&mut recording, &path.display().to_string()).map_err(|e| ("signals", e))?;
    }
    Ok(recording)
}
