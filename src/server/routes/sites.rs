//! `/v1/sites`: registering a site (geometry, recording, files or a map), adding tracks to a
//! map site, and reading sites, their routing and a window of their recording.

use super::*;

/// `POST /v1/sites` with a JSON body: a geometry, or tracks to induce one from.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RegisterSite {
    /// The new site's id (`A-Za-z0-9_.-`, 1–64 characters, not starting with a dot).
    #[schema(min_length = 1, max_length = 64, pattern = r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}$")]
    pub site_id: String,
    /// A `SiteGeometry` (movements, stop lines, signal mapping) to register as is.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub geometry: Option<serde_json::Value>,
    /// A recording in the JSON form (tracks, signals, signal mapping) to induce the geometry from.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub recording: Option<serde_json::Value>,
    /// Repair the recording instead of refusing it: drop non-finite, repeated and decreasing
    /// samples, split tracks at gaps over 1 s; the answer's `ingest_report` says what was done.
    #[serde(default)]
    pub repair: bool,
    /// The WGS84 origin of the site frame (metres east and north of it), for GeoJSON answers.
    #[serde(default)]
    pub origin: Option<GeoOrigin>,
}

/// Answer of a registration.
#[derive(Debug, Serialize, ToSchema)]
pub struct Registered {
    /// The site as stored.
    pub site: SiteRecord,
    /// The induction job, when the geometry is induced from tracks.
    pub job: Option<JobRecord>,
    /// What ingest checked, repaired and kept, when tracks were registered.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ingest_report: Option<IngestReport>,
}

pub(crate) fn import_field(prefix: &str, e: &ImportError) -> String {
    let loc = e.location();
    match (&loc.track, loc.row) {
        (Some(t), Some(r)) => format!("{prefix}.tracks[id={t}].samples[{r}]"),
        (Some(t), None) => format!("{prefix}.tracks[id={t}]"),
        (None, Some(r)) => format!("{prefix}[row {r}]"),
        (None, None) => prefix.to_string(),
    }
}

pub(crate) fn check_site_id(id: &str, field: &str) -> AppResult<()> {
    if registry::valid_id(id) {
        Ok(())
    } else {
        Err(ApiError::invalid(field, "must be 1–64 characters of A-Z a-z 0-9 _ . - (not starting with a dot)"))
    }
}

/// Registers a site: JSON `{site_id, geometry, origin?}` (ready at once) or `{site_id,
/// recording, origin?, repair?}` (a job induces the geometry), or a `multipart/form-data` upload
/// of SUMO (`format=sumo`, files `fcd` and optional `tls`), SinD (`format=sind`, files `tracks`
/// (repeatable) and optional `lights`) or TAF-BW/INTERACTION (`format=interaction`, files
/// `tracks` (repeatable, named `*_NNN.csv` by clip) and `meta`) files, or of a map
/// (`format=j2735_map|lanelet2`, file `map`; ready at once), with a `site_id` field and optional
/// `origin_lat_deg`/`origin_lon_deg`. `repair` (a JSON field or a form field `true`) repairs
/// instead of refusing; tracks come back with an `ingest_report`.
#[utoipa::path(post, path = "/v1/sites", tag = "sites",
    request_body(content((RegisterSite = "application/json"), (crate::server::upload::SiteForm = "multipart/form-data"))),
    security(("api_key" = [])),
    responses((status = 201, body = Registered), (status = 202, body = Registered), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 403, body = ErrorBody), (status = 409, body = ErrorBody), (status = 413, body = ErrorBody),
        (status = 415, body = ErrorBody), (status = 422, body = ErrorBody, description = "a field out of range, or a rule JSON Schema cannot state (ids that must match or exist, times that must increase)"),
        (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn register_site(State(state): St, _key: ApiKey, req: Request) -> AppResult<Response> {
    let content_type = req.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    if content_type.starts_with("multipart/form-data") {
        let registered = match crate::server::upload::site_from_multipart(req, &state, None).await? {
            crate::server::upload::Upload::Recording(recording, report, origin) => {
                register_recording(&state, recording, report, origin).await
            }
            crate::server::upload::Upload::Map(import) => {
                for note in &import.notes {
                    tracing::info!(site = %import.geometry.site_id, "map import: {note}");
                }
                register_geometry(&state, &import.geometry, import.origin, "map").await
            }
        };
        crate::util::release_freed_memory();
        return registered;
    }
    let req = req.map(|body| axum::body::Body::new(http_body_util::Limited::new(body, SITES_BODY_LIMIT)));
    let JsonBody(body) = JsonBody::<RegisterSite>::from_request_checked(req, &state).await?;
    register_json(&state, body).await
}

/// Registers a site from `POST /v1/sites`'s JSON body (also the gRPC `RegisterSite`): 201 with
/// a geometry, 202 with a recording and its induction job.
pub(crate) async fn register_json(state: &AppState, body: RegisterSite) -> AppResult<Response> {
    check_site_id(&body.site_id, "site_id")?;
    if let Some(origin) = &body.origin {
        origin.validate("origin").map_err(|e| ApiError::invalid(e.field, e.message))?;
    }
    match (body.geometry, body.recording) {
        (Some(g), None) => {
            let mut geometry = SiteGeometry::from_json(g.to_string().as_bytes())
                .map_err(|e| ApiError::invalid(format!("geometry.{}", e.field), e.message))?;
            if geometry.site_id != body.site_id {
                return Err(ApiError::invalid("geometry.site_id", format!("must equal site_id {:?}", body.site_id)));
            }
            geometry.site_id = body.site_id.clone();
            register_geometry(state, &geometry, body.origin, "uploaded").await
        }
        (None, Some(r)) => {
            let (recording, report) = json_recording(&r, body.repair, &body.site_id, "site_id")?;
            let registered = register_recording(state, recording, report, body.origin).await;
            crate::util::release_freed_memory();
            registered
        }
        (Some(_), Some(_)) => Err(ApiError::invalid("geometry", "give either geometry or recording, not both")),
        (None, None) => Err(ApiError::invalid("geometry", "give a geometry or a recording to induce one from")),
    }
}

/// Tracks for a site registered from a map, in the JSON form.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SiteTracks {
    /// A recording in the JSON form (tracks, signals, signal mapping), in the site's frame; its
    /// `site_id` must be the site's.
    #[schema(value_type = Object)]
    pub recording: serde_json::Value,
    /// Repair the recording instead of refusing it (as at registration).
    #[serde(default)]
    pub repair: bool,
}

/// Answer of adding tracks to a map site.
#[derive(Debug, Serialize, ToSchema)]
pub struct TracksAdded {
    /// The site as stored, its movements' `support` counted from the tracks.
    pub site: SiteRecord,
    /// What the tracks confirmed.
    pub refinement: crate::registry::refine::Refinement,
    /// What ingest checked, repaired and kept.
    pub ingest_report: IngestReport,
}

/// Adds tracks to a site registered from a map: cut to the map's extent, they become the site's
/// recording (for `evaluate`, `calibrate_idm` and `fine_tune` jobs) and count each movement's
/// `support`; the map's paths, stop lines and signal groups are kept. The body is the JSON form
/// (`{"recording", "repair"}`) or the registration's multipart form for tracks (`format=sumo`,
/// `sind` or `interaction`; `site_id` may be left out). Tracks are taken to be in the site's
/// frame: a form origin other than the site's is refused.
#[utoipa::path(post, path = "/v1/sites/{id}/tracks", tag = "sites",
    request_body(content((SiteTracks = "application/json"), (crate::server::upload::SiteForm = "multipart/form-data"))),
    params(("id" = String, Path, description = "A site registered from a map")),
    responses((status = 200, body = TracksAdded), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, description = "Not a map site, or it already has tracks", body = ErrorBody),
        (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
        (status = 422, body = ErrorBody, description = "a field out of range, or a rule JSON Schema cannot state (ids that must match, times that must increase)"),
        (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")),
    security(("api_key" = [])))]
pub async fn add_site_tracks(State(state): St, _key: ApiKey, Path(id): Path<String>, req: Request) -> AppResult<Response> {
    let site = state.registry.map_site_taking_tracks(&id).await?;
    let content_type = req.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let (recording, report) = if content_type.starts_with("multipart/form-data") {
        match crate::server::upload::site_from_multipart(req, &state, Some(&id)).await? {
            crate::server::upload::Upload::Recording(recording, report, origin) => {
                if origin.is_some() && origin != site.origin {
                    return Err(ApiError::invalid(
                        "origin_lat_deg",
                        "the tracks' origin differs from the site's: send them in the site's frame",
                    ));
                }
                (recording, report)
            }
            crate::server::upload::Upload::Map(_) => {
                return Err(ApiError::invalid("format", "a map: this route takes tracks (sumo, sind, interaction)"));
            }
        }
    } else {
        let req = req.map(|body| axum::body::Body::new(http_body_util::Limited::new(body, SITES_BODY_LIMIT)));
        let JsonBody(body) = JsonBody::<SiteTracks>::from_request_checked(req, &state).await?;
        json_recording(&body.recording, body.repair, &id, "the site in the path")?
    };
    let (site, refinement) = state.registry.admit_map_tracks(site, recording, state.core.policy()).await?;
    Ok(Json(TracksAdded { site, refinement, ingest_report: report }).into_response())
}

/// A recording sent in the JSON form (strict, or with `repair` mended), which must belong to site
/// `site_id` (`named` says where that id came from in the error), and its ingest report.
pub(crate) fn json_recording(value: &serde_json::Value, repair: bool, site_id: &str, named: &str) -> AppResult<(Recording, IngestReport)> {
    let invalid = |e: ImportError| ApiError::invalid(import_field("recording", &e), e.to_string());
    let read: fn(&str, &str) -> Result<Recording, ImportError> =
        if repair { crate::data::json::from_json_str_unvalidated } else { crate::data::json::from_json_str };
    let recording = read("recording", &value.to_string()).map_err(invalid)?;
    if recording.site_id != site_id {
        return Err(ApiError::invalid("recording.site_id", format!("must equal {named} ({site_id:?})")));
    }
    repair::ingest(recording, "recording", repair.then(RepairConfig::default)).map_err(invalid)
}

/// 409 naming `field`.
pub(crate) fn conflict(field: &str, message: String) -> ApiError {
    ApiError { field: Some(field.into()), ..ApiError::new(StatusCode::CONFLICT, "conflict", message) }
}

/// Stores a new site's geometry (ready at once, with its origin) and routes it.
async fn register_geometry(state: &AppState, geometry: &SiteGeometry, origin: Option<GeoOrigin>, source: &str) -> AppResult<Response> {
    let site = state.registry.admit_geometry_site(geometry, origin, source, state.core.policy()).await?;
    Ok((StatusCode::CREATED, Json(Registered { site, job: None, ingest_report: None })).into_response())
}

/// Stores a recording (and the origin of its frame) for a new site and queues its induction job;
/// the answer carries `report`.
pub(crate) async fn register_recording(
    state: &AppState,
    recording: Recording,
    report: IngestReport,
    origin: Option<GeoOrigin>,
) -> AppResult<Response> {
    let site = state.registry.admit_recording_site(recording, origin).await?;
    let job = state.jobs.submit(JobKind::InduceGeometry, serde_json::json!({ "site_id": site.id })).await?;
    Ok((StatusCode::ACCEPTED, Json(Registered { site, job: Some(job), ingest_report: Some(report) })).into_response())
}

/// Every site.
#[utoipa::path(get, path = "/v1/sites", tag = "sites", responses((status = 200, body = Vec<SiteRecord>), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn list_sites(State(state): St) -> AppResult<Json<Vec<SiteRecord>>> {
    Ok(Json(state.registry.sites().await?))
}

/// The site `id`, or 404 naming `field`.
pub(crate) async fn site_or_404(state: &AppState, id: &str, field: &str) -> AppResult<SiteRecord> {
    Ok(state.registry.site_or_not_found(id, field).await?)
}

/// One site; with `Accept: application/geo+json` its geometry as a GeoJSON FeatureCollection
/// (movement and stop-line LineStrings, WGS84), 409 when it has no origin or no geometry yet.
#[utoipa::path(get, path = "/v1/sites/{id}", tag = "sites", params(("id" = String, Path, description = "Site id")),
    responses((status = 200, description = "The site, or with `Accept: application/geo+json` a GeoJSON FeatureCollection (WGS84)",
            content((SiteRecord = "application/json"), ("application/geo+json"))),
        (status = 404, body = ErrorBody), (status = 409, body = ErrorBody), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn get_site(State(state): St, Path(id): Path<String>, headers: HeaderMap) -> AppResult<Response> {
    let site = site_or_404(&state, &id, "id").await?;
    if !geojson::wants_geojson(&headers) {
        return Ok(Json(site).into_response());
    }
    let origin = geojson::origin_of(&site, "id")?;
    let geometry =
        site.geometry.as_ref().ok_or_else(|| conflict("id", format!("site {id} has no geometry yet ({})", site.status.as_str())))?;
    Ok(geojson::response(geojson::site(geometry, &origin)))
}

/// A site's routing.
#[derive(Debug, Serialize, ToSchema)]
pub struct RoutingView {
    /// The site.
    pub site_id: String,
    /// The objective decisions minimise.
    pub objective: Objective,
    /// Residual threshold of the domain diagnosis.
    pub domain_threshold: f64,
    /// Whether any horizon's decision flags the site for inspection.
    pub domain_flag: bool,
    /// The latest decision per horizon, with evidence.
    pub decisions: Vec<Decision>,
}

/// The serving checkpoint per horizon with its evidence and the domain-diagnosis flag.
#[utoipa::path(get, path = "/v1/sites/{id}/routing", tag = "sites", params(("id" = String, Path, description = "Site id")),
    responses((status = 200, body = RoutingView), (status = 404, body = ErrorBody), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn get_routing(State(state): St, Path(id): Path<String>) -> AppResult<Json<RoutingView>> {
    site_or_404(&state, &id, "id").await?;
    let mut decisions = state.registry.decisions(&id).await?;
    if decisions.is_empty() {
        decisions = state.registry.reroute(&id, state.core.policy()).await?;
    }
    Ok(Json(RoutingView {
        site_id: id,
        objective: state.core.policy().objective,
        domain_threshold: state.core.policy().domain_threshold,
        domain_flag: decisions.iter().any(|d| d.domain_flag),
        decisions,
    }))
}

/// Longest window `GET /v1/sites/{id}/recording` answers, seconds (a minute of 50 agents at
/// 10 Hz is about 2 MB of JSON).
pub const MAX_RECORDING_WINDOW_S: f64 = 60.0;

/// Largest time a recording window is asked for, seconds (as a recording's sample times).
const MAX_RECORDING_TIME_S: f64 = 1.0e6;

/// A query string's parameters by name, strictly: a malformed query is 400, an unknown
/// parameter 422 naming it.
pub(crate) fn query_params(
    query: Result<Query<std::collections::BTreeMap<String, String>>, QueryRejection>,
    known: &[&str],
) -> AppResult<std::collections::BTreeMap<String, String>> {
    let Query(params) = query.map_err(|e| ApiError {
        field: Some("query".into()),
        ..ApiError::new(StatusCode::BAD_REQUEST, "malformed_query", e.body_text())
    })?;
    match params.keys().find(|k| !known.contains(&k.as_str())) {
        Some(k) => Err(ApiError::invalid(k.clone(), format!("unknown query parameter (known: {})", known.join(", ")))),
        None => Ok(params),
    }
}

/// Query parameter `name` as a finite number, if present (422 naming it otherwise).
pub(crate) fn query_f64(params: &std::collections::BTreeMap<String, String>, name: &str) -> AppResult<Option<f64>> {
    params
        .get(name)
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.abs() <= MAX_RECORDING_TIME_S)
                .ok_or_else(|| ApiError::invalid(name, format!("must be a number of seconds within ±{MAX_RECORDING_TIME_S} (got {v:?})")))
        })
        .transpose()
}

/// A window of a site's recording.
#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingWindow {
    /// The site.
    pub site_id: String,
    /// The window's start, seconds on the recording's clock.
    pub from_s: f64,
    /// The window's end (inclusive).
    pub to_s: f64,
    /// The whole recording's first sample time.
    pub start_s: f64,
    /// The whole recording's last sample time.
    pub end_s: f64,
    /// The longest window answered, seconds.
    pub max_window_s: f64,
    /// Every track with a sample in the window, its samples cut to the window.
    pub tracks: Vec<Track>,
    /// Every signal group's changes in the window, led by the change in force at `from_s`.
    pub signals: Vec<SignalWindow>,
}

/// One signal group's changes in a recording window.
#[derive(Debug, Serialize, ToSchema)]
pub struct SignalWindow {
    /// The controller's label for the group.
    pub group_id: String,
    /// The changes, in increasing time; the first may precede the window (the state in force at
    /// its start).
    pub changes: Vec<SignalStateChange>,
}

/// A signal change with its canonical state.
#[derive(Debug, Serialize, ToSchema)]
pub struct SignalStateChange {
    /// Time of the change, seconds on the recording's clock.
    pub t_s: f64,
    /// The controller's own label.
    pub raw_state: String,
    /// The site's canonical reading of it: `red`, `yellow`, `protected_green`,
    /// `permissive_green` or `unknown`.
    #[schema(value_type = String)]
    pub state: CanonicalSignal,
}

/// The answer for `recording`'s window `[from_s, to_s]` ([`Recording::window`]), each signal
/// change with its canonical state.
fn recording_window(recording: Recording, from_s: f64, to_s: f64) -> RecordingWindow {
    let (start_s, end_s) = recording.time_span_s().unwrap_or((0.0, 0.0));
    let Recording { site_id, tracks, signals, signal_mapping } = recording.window(from_s, to_s);
    let signals = signals
        .into_iter()
        .map(|log| {
            let changes = log
                .changes
                .into_iter()
                .map(|c| SignalStateChange {
                    t_s: c.t_s,
                    state: signal_mapping.canonical(&log.group_id, &c.raw_state),
                    raw_state: c.raw_state,
                })
                .collect();
            SignalWindow { group_id: log.group_id, changes }
        })
        .collect();
    RecordingWindow { site_id, from_s, to_s, start_s, end_s, max_window_s: MAX_RECORDING_WINDOW_S, tracks, signals }
}

/// A window of the recording a site was registered with (or given as a map site's tracks), for
/// replay: tracks cut to `[from_s, to_s]` and the signal states over it. `from_s` defaults to
/// the recording's start, `to_s` to `from_s` + 60 s; a window longer than 60 s is refused, so
/// page through a long recording. A site without a recording (a geometry or map alone) is 409.
#[utoipa::path(get, path = "/v1/sites/{id}/recording", tag = "sites",
    params(("id" = String, Path, description = "Site id"),
        ("from_s" = Option<f64>, Query, description = "Window start, seconds on the recording's clock (default: its first sample)", minimum = -1000000.0, maximum = 1000000.0),
        ("to_s" = Option<f64>, Query, description = "Window end, inclusive: at least `from_s`, at most `from_s` + 60 (default)", minimum = -1000000.0, maximum = 1000000.0)),
    responses((status = 200, body = RecordingWindow), (status = 400, body = ErrorBody, description = "a malformed query string"),
        (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "the site has no recording (registered from a geometry or a map without tracks)"),
        (status = 422, body = ErrorBody, description = "`from_s` or `to_s` not a finite number, `to_s` before `from_s`, a window over 60 s, or an unknown parameter"),
        (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn get_recording(
    State(state): St,
    Path(id): Path<String>,
    query: Result<Query<std::collections::BTreeMap<String, String>>, QueryRejection>,
) -> AppResult<Json<RecordingWindow>> {
    let params = query_params(query, &["from_s", "to_s"])?;
    let (from, to) = (query_f64(&params, "from_s")?, query_f64(&params, "to_s")?);
    if let (Some(from), Some(to)) = (from, to) {
        if to < from {
            return Err(ApiError::invalid("to_s", format!("must not precede from_s ({from})")));
        }
        if to - from > MAX_RECORDING_WINDOW_S {
            return Err(ApiError::invalid("to_s", format!("the window is over {MAX_RECORDING_WINDOW_S} s: page through the recording")));
        }
    }
    let site = site_or_404(&state, &id, "id").await?;
    let recording = state.registry.site_recording(&site).await?.ok_or_else(|| ApiError {
        field: Some("id".into()),
        ..ApiError::new(StatusCode::CONFLICT, "no_recording", format!("site {id} was registered without tracks ({})", site.source))
    })?;
    let start = recording.time_span_s().map_or(0.0, |(a, _)| a);
    let (from_s, to_s) = match (from, to) {
        (Some(f), Some(t)) => (f, t),
        (Some(f), None) => (f, f + MAX_RECORDING_WINDOW_S),
        (None, Some(t)) => (start.max(t - MAX_RECORDING_WINDOW_S).min(t), t),
        (None, None) => (start, start + MAX_RECORDING_WINDOW_S),
    };
    let window = tokio::task::spawn_blocking(move || recording_window(recording, from_s, to_s)).await.map_err(ApiError::internal)?;
    crate::util::release_freed_memory();
    Ok(Json(window))
}
