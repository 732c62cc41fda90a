//! `multipart/form-data` site registration: SUMO (`format=sumo`: `fcd` parquet or XML, optional
//! `tls` state file, optional `classes` JSON of SUMO type id → class, optional `net` network
//! whose `<location>` georeferences the tracks), SinD (`format=sind`:
//! one or more `tracks` CSV files, optional `lights` CSV) or TAF-BW/INTERACTION
//! (`format=interaction`: one or more `tracks` clip CSVs named `*_NNN.csv` by clip id, and the
//! `meta` CSV). Any of them may bring its signal states in a standard form instead: a `signals`
//! file with `signals_format` (`j2735_spat`, `atspm`, `interaction_signals`) and an optional
//! `signals_epoch` replace the recording's signal logs and mapping (`data::signals`). An optional
//! `repair` field (`true`/`false`) asks for forgiving ingest. The files
//! are written to a private directory under `uploads/`, read by the crate's importers and
//! [`crate::data::repair::ingest`] on a blocking thread, and removed; the site keeps the
//! resulting recording in the JSON form. A map (`format=j2735_map|lanelet2|opendrive`, file `map`) is read
//! in memory into a geometry. With any format, `origin_lat_deg` and `origin_lon_deg` give the
//! WGS84 origin of the site frame.

use std::path::PathBuf;
use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Request};

use super::AppState;
use super::error::ApiError;
use crate::data::repair::{self, IngestReport, RepairConfig, RowChecks};
use crate::data::signals::{Epoch, SignalFormat};
use crate::data::sumo::ClassMap;
use crate::data::{AgentClass, ImportError, Recording, interaction};
use crate::geometry::geo::{GeoOrigin, georeference_by_sumo_net};
use crate::geometry::maps::{self, MapFormat, MapImport, MapOptions};
use crate::util::atomic::StagedFile;

enum Format {
    Sumo,
    Sind,
    Interaction,
    Map(MapFormat),
}

/// What a registration form holds: tracks to induce a geometry from, or a map read into one.
pub enum Upload {
    /// A validated recording, its ingest report and the origin of its frame, when the form gave one.
    Recording(Recording, IngestReport, Option<GeoOrigin>),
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

/// The registration form (`multipart/form-data`), part by part, for the OpenAPI document; the
/// reader is [`site_from_multipart`]. Which parts a format needs is said on each.
#[derive(utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
pub struct SiteForm {
    /// The new site's id (`A-Za-z0-9_.-`, 1–64 characters); optional on `/v1/sites/{id}/tracks`.
    #[schema(pattern = "^[A-Za-z0-9_.-]{1,64}$")]
    site_id: Option<String>,
    /// `sumo`, `sind`, `interaction` (tracks) or `j2735_map`, `lanelet2`, `opendrive` (a map).
    #[schema(pattern = "^(sumo|sind|interaction|j2735_map|lanelet2|opendrive)$")]
    format: String,
    /// `true` repairs the tracks instead of refusing them (default `false`).
    #[schema(pattern = "^(true|false)$")]
    repair: Option<String>,
    /// `sumo`: JSON object of SUMO type id → class (empty: none) (`car`, `truck`, `bus`, `motorcycle`, `bicycle`, `pedestrian`).
    classes: Option<String>,
    /// `sumo`: the FCD output, parquet or XML.
    #[schema(format = Binary)]
    fcd: Option<String>,
    /// `sumo`: traffic-light states (`SaveTLSStates`/`SaveTLSSwitchStates` output).
    #[schema(format = Binary)]
    tls: Option<String>,
    /// `sumo`: the network (`.net.xml`); a `<location>` with a projection georeferences the tracks.
    #[schema(format = Binary)]
    net: Option<String>,
    /// `sind`: one or more track CSVs; `interaction`: one or more clip CSVs named `*_NNN.csv`.
    #[schema(format = Binary)]
    tracks: Option<Vec<String>>,
    /// `sind`: the traffic-light CSV.
    #[schema(format = Binary)]
    lights: Option<String>,
    /// `interaction`: `meta_data.csv` (clip times, WGS84 origin).
    #[schema(format = Binary)]
    meta: Option<String>,
    /// Signal states in a standard form, replacing the recording's own.
    #[schema(format = Binary)]
    signals: Option<String>,
    /// The form of `signals`: `j2735_spat`, `atspm` or `interaction_signals`.
    #[schema(pattern = "^(j2735_spat|atspm|interaction_signals)$")]
    signals_format: Option<String>,
    /// The recording time 0 s on the `signals` clock: `first` (its first event), seconds on that
    /// clock, or a date-time (`2024-04-15 12:00:00`).
    signals_epoch: Option<String>,
    /// A map: J2735 MAP JSON, Lanelet2 OSM XML or OpenDRIVE XML.
    #[schema(format = Binary)]
    map: Option<String>,
    /// WGS84 latitude of the site frame's origin (with `origin_lon_deg`).
    #[schema(minimum = -90.0, maximum = 90.0)]
    origin_lat_deg: Option<f64>,
    /// WGS84 longitude of the site frame's origin (with `origin_lat_deg`).
    #[schema(minimum = -180.0, maximum = 180.0)]
    origin_lon_deg: Option<f64>,
}

/// Reads the multipart form of `req` into a validated recording (with its ingest report) or map.
/// With `known_site` (tracks for a registered site) the form's `site_id` may be left out, and
/// must name that site when given.
pub async fn site_from_multipart(req: Request, state: &Arc<AppState>, known_site: Option<&str>) -> Result<Upload, ApiError> {
    let mut form = Multipart::from_request(req, state)
        .await
        .map_err(|e| ApiError { field: Some("body".into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) })?;
    let dir = state.registry.dir().join("uploads").join(format!("form-{:016x}", rand::random::<u64>()));
    std::fs::create_dir_all(&dir).map_err(ApiError::internal)?;
    let result = read_form(&mut form, dir.clone(), known_site).await;
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// Streams one uploaded file into `file` chunk by chunk, so an upload's size costs disk, not
/// memory. Returns the file's first bytes (up to 8), for sniffing its format. A body over the
/// route's limit is 413, naming the field being read.
async fn save_field(mut field: axum::extract::multipart::Field<'_>, name: &str, file: &mut StagedFile) -> Result<Vec<u8>, ApiError> {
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
    Ok(head)
}

async fn read_form(form: &mut Multipart, dir: PathBuf, known_site: Option<&str>) -> Result<Upload, ApiError> {
    let (mut site_id, mut format, mut classes, mut repair) = (None, None, default_classes(), false);
    let (mut fcd, mut tls, mut tracks, mut lights, mut meta, mut net) = (None, None, Vec::new(), None, None, None);
    let mut track_names = Vec::new();
    let (mut map, mut origin_lat, mut origin_lon) = (None, None, None);
    let (mut signals, mut signals_format, mut signals_epoch) = (None, None, None);
    let bad = |field: &str, e: &dyn std::fmt::Display| ApiError::invalid(field, e.to_string());
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| ApiError { field: Some("body".into()), ..ApiError::new(e.status(), "malformed_multipart", e.body_text()) })?
    {
        let name = field.name().unwrap_or("").to_string();
        let field_file_name = field.file_name().unwrap_or("").to_string();
        let file_name = field_file_name.to_ascii_lowercase();
        if matches!(name.as_str(), "fcd" | "tls" | "net" | "tracks" | "lights" | "meta" | "signals") {
            // Files are streamed to disk; a track file keeps its own name (after its index), so
            // that errors name it, the others are named by field, with the extension the
            // importers pick their parser by.
            let own: String = field_file_name.chars().filter(|c| c.is_ascii_alphanumeric() || "_-.".contains(*c)).take(80).collect();
            let mut staged = StagedFile::create(&dir.join(format!("{name}-{}", tracks.len()))).await.map_err(ApiError::internal)?;
            let head = save_field(field, &name, &mut staged).await?;
            let parquet = file_name.ends_with(".parquet") || head.starts_with(b"PAR1");
            let ext = match name.as_str() {
                "fcd" if parquet => "parquet",
                "fcd" | "tls" | "net" => "xml",
                "signals" => "data",
                _ => "csv",
            };
            let path = match name.as_str() {
                "tracks" if !own.is_empty() => dir.join(format!("{}-{own}", tracks.len())),
                _ => dir.join(format!("{name}-{}.{ext}", tracks.len())),
            };
            staged.commit_as(&path).await.map_err(ApiError::internal)?;
            match name.as_str() {
                "fcd" => fcd = Some(path),
                "tls" => tls = Some(path),
                "net" => net = Some(path),
                "tracks" => {
                    tracks.push(path);
                    track_names.push(field_file_name);
                }
                "meta" => meta = Some(path),
                "signals" => signals = Some(path),
                _ => lights = Some(path),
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
                    "interaction" => Format::Interaction,
                    other => match MapFormat::parse(other) {
                        Some(f) => Format::Map(f),
                        None => {
                            return Err(ApiError::invalid(
                                "format",
                                format!("unknown format {other:?} (sumo, sind, interaction, {})", MapFormat::names()),
                            ));
                        }
                    },
                })
            }
            "repair" => {
                repair = match text()?.as_str() {
                    "true" => true,
                    "false" => false,
                    other => return Err(ApiError::invalid("repair", format!("must be true or false (got {other:?})"))),
                }
            }
            // An empty part is no mapping (form builders send empty fields).
            "classes" if bytes.iter().all(u8::is_ascii_whitespace) => {}
            "classes" => {
                let extra: std::collections::BTreeMap<String, String> = serde_json::from_slice(&bytes)
                    .map_err(|e| ApiError::invalid("classes", format!("must be a JSON object of SUMO type id → class name: {e}")))?;
                for (k, v) in extra {
                    let class =
                        AgentClass::parse(&v).ok_or_else(|| ApiError::invalid(format!("classes.{k}"), format!("unknown class {v:?}")))?;
                    classes.insert(k, class);
                }
            }
            "map" => map = Some((if file_name.is_empty() { "map".to_string() } else { file_name.clone() }, bytes.to_vec())),
            "origin_lat_deg" | "origin_lon_deg" => {
                let value = text()?.parse::<f64>().map_err(|e| bad(&name, &e))?;
                *(if name == "origin_lat_deg" { &mut origin_lat } else { &mut origin_lon }) = Some(value);
            }
            "signals_format" => signals_format = Some(SignalFormat::parse(&text()?).map_err(|e| ApiError::invalid("signals_format", e))?),
            "signals_epoch" => signals_epoch = Some(Epoch::parse(&text()?).map_err(|e| ApiError::invalid("signals_epoch", e))?),
            other => {
                return Err(ApiError::invalid(
                    other,
                    "unknown form field (site_id, format, repair, classes, fcd, tls, net, tracks, lights, meta, signals, signals_format, signals_epoch, map, origin_lat_deg, origin_lon_deg)",
                ));
            }
        }
    }
    let site_id = match (site_id, known_site) {
        (Some(id), Some(known)) if id != known => {
            return Err(ApiError::invalid("site_id", format!("must equal the site in the path ({known:?})")));
        }
        (Some(id), _) => id,
        (None, Some(known)) => known.to_string(),
        (None, None) => return Err(ApiError::invalid("site_id", "missing")),
    };
    if !crate::registry::valid_id(&site_id) {
        return Err(ApiError::invalid("site_id", "must be 1–64 characters of A-Z a-z 0-9 _ . -"));
    }
    let format = format.ok_or_else(|| ApiError::invalid("format", format!("missing (sumo, sind, interaction, {})", MapFormat::names())))?;
    let origin = match (origin_lat, origin_lon) {
        (Some(lat), Some(lon)) => {
            Some(GeoOrigin::new(lat, lon, "origin").map_err(|e| ApiError::invalid(e.field.replace("origin.", "origin_"), e.message))?)
        }
        (None, None) => None,
        (Some(_), None) => return Err(ApiError::invalid("origin_lon_deg", "missing: give both origin_lat_deg and origin_lon_deg")),
        (None, Some(_)) => return Err(ApiError::invalid("origin_lat_deg", "missing: give both origin_lat_deg and origin_lon_deg")),
    };
    let signals = match (signals, signals_format) {
        (Some(path), Some(format)) => Some((path, format, signals_epoch)),
        (None, None) if signals_epoch.is_none() => None,
        (Some(_), None) => {
            return Err(ApiError::invalid(
                "signals_format",
                "missing: the form of the signals file (j2735_spat, atspm, interaction_signals)",
            ));
        }
        (None, _) => return Err(ApiError::invalid("signals", "missing: signals_format and signals_epoch need a signals file")),
    };
    // The importer of the format, run on a blocking thread; its errors name the form field.
    // A TAF-BW recording carries its own origin (`meta`), which a form's origin fields override;
    // a georeferenced SUMO network (`net`) moves the tracks onto the plane at its own origin.
    type Read = Box<dyn FnOnce() -> Result<(Recording, Option<OwnOrigin>), (&'static str, ImportError)> + Send>;
    let (read, main_field): (Read, &'static str) = match format {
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
            let form_origin = origin.is_some();
            let read = move || {
                let mut recording = crate::data::sumo::read_recording(&site_id, &fcd, tls.as_deref(), &classes).map_err(|e| ("fcd", e))?;
                let Some(net) = net else { return Ok((recording, None)) };
                let at = || crate::data::Location::file(&net.display().to_string());
                let own = georeference_by_sumo_net(&mut recording, &net).map_err(|e| ("net", e))?;
                if own.is_some() && form_origin {
                    let message = "the network is georeferenced (projParameter); give no origin_lat_deg/origin_lon_deg";
                    return Err(("net", ImportError::invalid(at(), message)));
                }
                Ok((recording, own.map(|o| OwnOrigin { lat_deg: o.lat_deg, lon_deg: o.lon_deg, field: "net" })))
            };
            (Box::new(read) as Read, "fcd")
        }
        Format::Sind => {
            if tracks.is_empty() {
                return Err(ApiError::invalid("tracks", "missing: at least one SinD track CSV"));
            }
            let read = move || {
                crate::data::sind::read_recording(&site_id, &tracks, lights.as_deref()).map(|r| (r, None)).map_err(|e| ("tracks", e))
            };
            (Box::new(read) as Read, "tracks")
        }
        Format::Interaction => {
            if tracks.is_empty() {
                return Err(ApiError::invalid("tracks", "missing: at least one track CSV (vehicle_tracks_NNN.csv)"));
            }
            let meta = meta.ok_or_else(|| ApiError::invalid("meta", "missing: the clips' meta_data.csv"))?;
            let mut clips = Vec::with_capacity(tracks.len());
            for (path, name) in tracks.into_iter().zip(&track_names) {
                let id = interaction::clip_id(name).ok_or_else(|| {
                    ApiError::invalid("tracks", format!("file name {name:?} does not end in its clip id (vehicle_tracks_000.csv)"))
                })?;
                clips.push((id, path));
            }
            let checks = if repair { RowChecks::KeepForRepair } else { RowChecks::Reject };
            let read = move || {
                let meta_name = meta.display().to_string();
                interaction::read_recording(&site_id, &clips, &meta, checks)
                    .map(|import| {
                        (
                            import.recording,
                            Some(OwnOrigin { lat_deg: import.origin_lat_deg, lon_deg: import.origin_lon_deg, field: "meta" }),
                        )
                    })
                    .map_err(|e| (if e.location().source == meta_name { "meta" } else { "tracks" }, e))
            };
            (Box::new(read) as Read, "tracks")
        }
    };
    let cfg = repair.then(RepairConfig::default);
    let imported = tokio::task::spawn_blocking(move || {
        let (recording, own_origin) = read()?;
        let recording = with_signals(recording, signals)?;
        repair::ingest(recording, "upload", cfg).map(|(r, report)| (r, report, own_origin)).map_err(|e| (main_field, e))
    })
    .await;
    let dir_text = dir.display().to_string();
    let (recording, report, own_origin) =
        imported.map_err(ApiError::internal)?.map_err(|(field, e)| ApiError::invalid(field, e.to_string().replace(&dir_text, "upload")))?;
    let origin = match (origin, own_origin) {
        (Some(o), _) => Some(o),
        (None, Some(own)) => Some(GeoOrigin::new(own.lat_deg, own.lon_deg, "origin").map_err(|e| ApiError::invalid(own.field, e.message))?),
        (None, None) => None,
    };
    Ok(Upload::Recording(recording, report, origin))
}

/// The origin a recording's own files give, and the form field that gave it.
struct OwnOrigin {
    lat_deg: f64,
    lon_deg: f64,
    field: &'static str,
}

/// The recording with its signal logs and mapping replaced by those of the `signals` file, when
/// the form has one.
fn with_signals(
    mut recording: Recording,
    signals: Option<(PathBuf, SignalFormat, Option<Epoch>)>,
) -> Result<Recording, (&'static str, crate::data::ImportError)> {
    if let Some((path, format, epoch)) = signals {
        let import = crate::data::signals::read_signals(&path, format, epoch).map_err(|e| ("signals", e))?;
        import.apply_to(&mut recording, &path.display().to_string()).map_err(|e| ("signals", e))?;
    }
    Ok(recording)
}
