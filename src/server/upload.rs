//! `multipart/form-data` site registration: SUMO (`format=sumo`: `fcd` parquet or XML, optional
//! `tls` state file, optional `classes` JSON of SUMO type id → class) or SinD (`format=sind`:
//! one or more `tracks` CSV files, optional `lights` CSV). The files are written to a private
//! directory under `uploads/`, read by the crate's importers on a blocking thread, and removed;
//! the site keeps the resulting recording in the JSON form.

use std::path::PathBuf;
use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Request};

use super::AppState;
use super::error::ApiError;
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

/// Streams one uploaded file to `path` chunk by chunk, so an upload's size costs disk, not
/// memory. Returns the file's first bytes (up to 8), for sniffing its format.
/// A body over the route's limit is 413, naming the field being read.
async fn save_field(mut field: axum::extract::multipart::Field<'_>, name: &str, path: &std::path::Path) -> Result<Vec<u8>, ApiError> {
    use tokio::io::AsyncWriteExt;
    let mut file = tokio::fs::File::create(path).await.map_err(ApiError::internal)?;
    let mut head = Vec::new();
    while let Some(chunk) = field
        .chunk()
        .await
        .map_err(|e| ApiError { field: Some(name.into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) })?
    {
        if head.len() < 8 {
            head.extend(chunk.iter().take(8 - head.len()));
        }
        file.write_all(&chunk).await.map_err(ApiError::internal)?;
    }
    file.flush().await.map_err(ApiError::internal)?;
    Ok(head)
}

async fn read_form(form: &mut Multipart, dir: PathBuf) -> Result<Recording, ApiError> {
    let (mut site_id, mut format, mut classes) = (None, None, default_classes());
    let (mut fcd, mut tls, mut tracks, mut lights) = (None, None, Vec::new(), None);
    let bad = |field: &str, e: &dyn std::fmt::Display| ApiError::invalid(field, e.to_string());
    while let Some(field) = form.next_field().await.map_err(|e| {
        ApiError { field: Some("body".into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) }
    })? {
        let name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().unwrap_or("").to_ascii_lowercase();
        if matches!(name.as_str(), "fcd" | "tls" | "tracks" | "lights") {
            let path = dir.join(format!("{name}-{}", tracks.len()));
            let head = save_field(field, &name, &path).await?;
            let parquet = file_name.ends_with(".parquet") || head.starts_with(b"PAR1");
            let ext = match name.as_str() {
                "fcd" if parquet => "parquet",
                "fcd" | "tls" => "xml",
                _ => "csv",
            };
            // The importers pick their parser by extension.
            let named = path.with_extension(ext);
            std::fs::rename(&path, &named).map_err(ApiError::internal)?;
            match name.as_str() {
                "fcd" => fcd = Some(named),
                "tls" => tls = Some(named),
                "tracks" => tracks.push(named),
                _ => lights = Some(named),
            }
            continue;
        }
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
            other => return Err(ApiError::invalid(other, "unknown form field (site_id, format, classes, fcd, tls, tracks, lights)")),
        }
    }
    let site_id = site_id.ok_or_else(|| ApiError::invalid("site_id", "missing"))?;
    if !crate::registry::valid_id(&site_id) {
        return Err(ApiError::invalid("site_id", "must be 1–64 characters of A-Z a-z 0-9 _ . -"));
    }
    let format = format.ok_or_else(|| ApiError::invalid("format", "missing (sumo or sind)"))?;
    let imported = match format {
        Format::Sumo => {
            let fcd = fcd.ok_or_else(|| ApiError::invalid("fcd", "missing: the SUMO FCD file (parquet or XML)"))?;
            tokio::task::spawn_blocking(move || {
                crate::data::sumo::read_recording(&site_id, &fcd, tls.as_deref(), &classes).map_err(|e| ("fcd", e))
            })
            .await
        }
        Format::Sind => {
            if tracks.is_empty() {
                return Err(ApiError::invalid("tracks", "missing: at least one SinD track CSV"));
            }
            tokio::task::spawn_blocking(move || {
                crate::data::sind::read_recording(&site_id, &tracks, lights.as_deref()).map_err(|e| ("tracks", e))
            })
            .await
        }
    };
    let dir_text = dir.display().to_string();
    imported
        .map_err(ApiError::internal)?
        .map_err(|(field, e)| ApiError::invalid(field, e.to_string().replace(&dir_text, "upload")))
}
