//! What the registry admits from a client: a new site (from a geometry or a recording to induce
//! one from), tracks added to a site registered from a map, and a job's parameters
//! ([`super::work::validate`]). Each rule refuses with a [`Refused`] that names the field; the
//! service adapters only map it to their status codes.

use super::refine::{Refinement, confirm_movements};
use super::{Registry, RegistryError, RoutingPolicy, SiteRecord, SiteStatus};
use crate::data::Recording;
use crate::geometry::SiteGeometry;
use crate::geometry::geo::GeoOrigin;

/// A client's input that a rule refuses; `field` is its path in the request.
#[derive(Debug, thiserror::Error)]
pub enum Refused {
    /// Out of its range or otherwise malformed.
    #[error("{field}: {message}")]
    Invalid {
        /// The offending field.
        field: String,
        /// The rule it breaks.
        message: String,
    },
    /// An id that names no site or checkpoint.
    #[error("{field}: {message}")]
    NotFound {
        /// The offending field.
        field: String,
        /// What is missing.
        message: String,
    },
    /// The site is not in the state the request needs (or is registered already).
    #[error("{field}: {message}")]
    Conflict {
        /// The offending field.
        field: String,
        /// The state the site is in.
        message: String,
    },
    /// The registry did not answer, or holds something malformed.
    #[error(transparent)]
    Registry(#[from] RegistryError),
}

impl Refused {
    /// Refused as malformed.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Refused {
        Refused::Invalid { field: field.into(), message: message.into() }
    }

    /// Refused in the site's present state.
    pub fn conflict(field: impl Into<String>, message: impl Into<String>) -> Refused {
        Refused::Conflict { field: field.into(), message: message.into() }
    }
}

/// `recording` must hold a vehicle track for `purpose` (inducing or confirming movements).
fn has_vehicle_track(recording: &Recording, purpose: &str) -> Result<(), Refused> {
    if recording.tracks.iter().any(|t| t.class.is_vehicle()) {
        Ok(())
    } else {
        Err(Refused::invalid("recording.tracks", format!("holds no vehicle track to {purpose}")))
    }
}

impl Registry {
    /// The site `id` or 404 naming `field`.
    pub async fn site_or_not_found(&self, id: &str, field: &str) -> Result<SiteRecord, Refused> {
        self.site(id).await?.ok_or_else(|| Refused::NotFound { field: field.into(), message: format!("no site {id:?}") })
    }

    /// The site `id`, ready to predict at: 404 naming `field` when unknown, 409 while its
    /// geometry is being induced or failed.
    pub async fn ready_site(&self, id: &str, field: &str) -> Result<SiteRecord, Refused> {
        let site = self.site_or_not_found(id, field).await?;
        if site.status != SiteStatus::Ready {
            return Err(Refused::conflict(field, format!("site {} is not ready ({})", site.id, site.status.as_str())));
        }
        Ok(site)
    }

    /// Registers a site from its geometry, ready at once with its `origin`, and routes it; a
    /// site id taken already is a conflict on `site_id`.
    pub async fn admit_geometry_site(
        &self,
        geometry: &SiteGeometry,
        origin: Option<GeoOrigin>,
        source: &str,
        policy: &RoutingPolicy,
    ) -> Result<SiteRecord, Refused> {
        if !self.add_ready_site(geometry, origin, source).await? {
            return Err(Refused::conflict("site_id", format!("site {} is already registered", geometry.site_id)));
        }
        self.reroute(&geometry.site_id, policy).await?;
        self.site_or_not_found(&geometry.site_id, "site_id").await
    }

    /// Stores `recording` for a new site whose geometry a job will induce (the caller submits
    /// it), with the `origin` of its frame. It needs a vehicle track; a site id taken already is
    /// a conflict on `site_id`.
    pub async fn admit_recording_site(&self, recording: Recording, origin: Option<GeoOrigin>) -> Result<SiteRecord, Refused> {
        has_vehicle_track(&recording, "induce movements from")?;
        if !self.add_inducing_site(&recording).await? {
            return Err(Refused::conflict("site_id", format!("site {} is already registered", recording.site_id)));
        }
        let site_id = recording.site_id.clone();
        // Stored: free it before the induction job loads its own copy.
        drop(recording);
        if let Some(origin) = origin {
            self.set_site_origin(&site_id, origin).await?;
        }
        self.site_or_not_found(&site_id, "site_id").await
    }

    /// The site `id` if it may take tracks: registered from a map, with none yet (404 or 409 on
    /// `id` otherwise).
    pub async fn map_site_taking_tracks(&self, id: &str) -> Result<SiteRecord, Refused> {
        let site = self.site_or_not_found(id, "id").await?;
        if site.source != "map" {
            let why = format!("was registered from {} data, not a map: its tracks are its registration", site.source);
            return Err(Refused::conflict("id", format!("site {id} {why}")));
        }
        if site.recording_path.is_some() {
            return Err(Refused::conflict("id", format!("site {id} already has tracks")));
        }
        if site.geometry.is_none() {
            return Err(RegistryError::Corrupt(format!("map site {id} has no geometry")).into());
        }
        Ok(site)
    }

    /// Attaches `recording` to the map `site` ([`Registry::map_site_taking_tracks`]): cut to the
    /// map's extent, its vehicle tracks count each movement's support, and the site is routed
    /// again. It needs a vehicle track inside the extent.
    pub async fn admit_map_tracks(
        &self,
        site: SiteRecord,
        recording: Recording,
        policy: &RoutingPolicy,
    ) -> Result<(SiteRecord, Refinement), Refused> {
        has_vehicle_track(&recording, "confirm movements with")?;
        let geometry = site.geometry.ok_or_else(|| RegistryError::Corrupt(format!("map site {} has no geometry", site.id)))?;
        let (refined, recording, refinement) = tokio::task::spawn_blocking(move || confirm_movements(geometry, recording))
            .await
            .map_err(|e| RegistryError::Corrupt(format!("confirming movements: {e}")))?;
        if refinement.vehicle_tracks == 0 {
            return Err(Refused::invalid("recording.tracks", "no vehicle track runs inside the map's extent"));
        }
        if !self.attach_map_tracks(&recording, &refined).await? {
            return Err(Refused::conflict("id", format!("site {} already has tracks", site.id)));
        }
        drop(recording);
        crate::util::release_freed_memory();
        self.reroute(&site.id, policy).await?;
        Ok((self.site_or_not_found(&site.id, "id").await?, refinement))
    }
}
