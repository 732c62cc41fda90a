//! `multipart/form-data` site registration: SUMO (`format=sumo`: `fcd` parquet or XML, optional
//! `tls` state file, optional `classes` JSON of SUMO type id → class) or SinD (`format=sind`:
//! one or more `tracks` CSV files, optional `lights` CSV). The files are written to a private
//! directory under `uploads/`, read by the crate's importers on a blocking thread, and removed;
//! the site keeps the resulting recording in the JSON form. A map (`format=j2735_map|lanelet2`,
//! file `map`) is read in memory into a geometry. With any format, `origin_lat_deg` and
//! `origin_lon_deg` give the WGS84 origin of the site frame.

use std::path::PathBuf;
use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Request};

use super::AppState;
use super::error::ApiError;
use crate::data::sumo::ClassMap;
use crate::data::{AgentClass, Recording};
use crate::geometry::geo::GeoOrigin;
use crate::geometry::maps::{self, MapFormat, MapImport, MapOptions};

enum Format {
    Sumo,
    Sind,
    Map(MapFormat),
}

/// What a registration form holds: tracks to induce a geometry from, or a map read into one.
pub enum Upload {
    /// A validated recording and the origin of its frame, when the form gave one.
    Recording(Recording, Option<GeoOrigin>),
    /// A map's geometry and origin.
    Map(MapImport),
}

/// The SUMO type ids mapped by default: the class names themselves and SUMO's default types.
fn default_classes() -> ClassMap {
    let mut m: ClassMap = AgentClass::ALL.iter().map(|c| (c.as_str().to_string(), *c)).collect();
    for (k, v) in [("DEFAULT_VEHTYPE", AgentClass::Car), ("DEFAULT_PEDTYPE", AgentClass::Pedestrian), ("ped", AgentClass::Pedestrian)] {
        m.insert(k.to_string(), v);
    }
    m
}

/// Reads the multipart form of `req` into a validated recording or map.
pub async fn site_from_multipart(req: Request, state: &Arc<AppState>) -> Result<Upload, ApiError> {
    let mut form = Multipart::from_request(req, state)
        .await
        .map_err(|e| ApiError { field: Some("body".into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) })?;
    let dir = state.registry.dir().join("uploads").join(format!("form-{:016x}", rand::random::<u64>()));
    std::fs::create_dir_all(&dir).map_err(ApiError::internal)?;
    let result = read_form(&mut form, dir.clone()).await;
    let _ = std::fs::remove_dir_all(&dir);
    result
}

async fn read_form(form: &mut Multipart, dir: PathBuf) -> Result<Upload, ApiError> {
    let (mut site_id, mut format, mut classes) = (None, None, default_classes());
    let (mut fcd, mut tls, mut tracks, mut lights) = (None, None, Vec::new(), None);
    let (mut map, mut origin_lat, mut origin_lon) = (None, None, None);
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
                    other => match MapFormat::parse(other) {
                        Some(f) => Format::Map(f),
                        None => return Err(ApiError::invalid("format", format!("unknown format {other:?} (sumo, sind, {})", MapFormat::names()))),
                    },
                })
            }
            "map" => map = Some((if file_name.is_empty() { "map".to_string() } else { file_name.clone() }, bytes.to_vec())),
            "origin_lat_deg" | "origin_lon_deg" => {
                let value = text()?.parse::<f64>().map_err(|e| bad(&name, &e))?;
                *(if name == "origin_lat_deg" { &mut origin_lat } else { &mut origin_lon }) = Some(value);
            }
            "classes" => {
                let extra: std::collections::BTreeMap<String, String> = super::routes::parse_field(&bytes)?;
                for (k, v) in extra {
                    let class = AgentClass::parse(&v).ok_or_else(|| ApiError::invalid(format!("classes.{k}"), format!("unknown class {v:?}")))?;
                    classes.insert(k, class);
                }
            }
            "fcd" | "tls" | "tracks" | "lights" => {
                let parquet = file_name.ends_with(".parquet") || bytes.starts_with(b"PAR1");
                let ext = match name.as_str() {
                    "fcd" if parquet => "parquet",
                    "fcd" | "tls" => "xml",
                    _ => "csv",
                };
                let path = dir.join(format!("{name}-{}.{ext}", tracks.len()));
                std::fs::write(&path, &bytes).map_err(ApiError::internal)?;
                match name.as_str() {
                    "fcd" => fcd = Some(path),
                    "tls" => tls = Some(path),
                    "tracks" => tracks.push(path),
                    _ => lights = Some(path),
                }
            }
            other => return Err(ApiError::invalid(other, "unknown form field (site_id, format, classes, fcd, tls, tracks, lights, map, origin_lat_deg, origin_lon_deg)")),
        }
    }
    let site_id = site_id.ok_or_else(|| ApiError::invalid("site_id", "missing"))?;
    if !crate::registry::valid_id(&site_id) {
        return Err(ApiError::invalid("site_id", "must be 1–64 characters of A-Z a-z 0-9 _ . -"));
    }
    let format = format.ok_or_else(|| ApiError::invalid("format", format!("missing (sumo, sind, {})", MapFormat::names())))?;
    let origin = match (origin_lat, origin_lon) {
        (Some(lat), Some(lon)) => Some(GeoOrigin::new(lat, lon, "origin").map_err(|e| ApiError::invalid(e.field.replace("origin.", "origin_"), e.message))?),
        (None, None) => None,
        (Some(_), None) => return Err(ApiError::invalid("origin_lon_deg", "missing: give both origin_lat_deg and origin_lon_deg")),
        (None, Some(_)) => return Err(ApiError::invalid("origin_lat_deg", "missing: give both origin_lat_deg and origin_lon_deg")),
    };
    let imported = match format {
        Format::Map(map_format) => {
            let (file, bytes) = map.ok_or_else(|| ApiError::invalid("map", "missing: the map file"))?;
            let options = MapOptions { origin };
            return tokio::task::spawn_blocking(move || maps::import(map_format, &site_id, &file, &bytes, options))
                .await
                .map_err(ApiError::internal)?
                .map(Upload::Map)
                .map_err(|e| ApiError::invalid("map", e.to_string()));
        }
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
        .map(|recording| Upload::Recording(recording, origin))
        .map_err(|(field, e)| ApiError::invalid(field, e.to_string().replace(&dir_text, "upload")))
}
