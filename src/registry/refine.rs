//! Tracks added to a site registered from a map: they confirm the map's movements and become the
//! site's recording (for `evaluate`, `calibrate_idm` and `fine_tune` jobs and replayed context).
//!
//! The map stays the authority on paths, stop lines and signal groups, which tracks from a
//! limited field of view and interval cannot replace. Each vehicle track, cut to the map's
//! extent (the bounding box of the movement paths, widened by the matching distance, since a
//! recording may reach further out than a map's approaches), is assigned to the movement whose
//! path it follows best (the baselines' rule: [`crate::baselines::assign_movement`]); a
//! movement's `support` becomes the number of tracks assigned to it. Movements no track follows are kept (the interval may not have used them) and
//! listed as unconfirmed.

use serde::Serialize;
use utoipa::ToSchema;

use crate::data::Recording;
use crate::geometry::SiteGeometry;

/// What the tracks confirmed of a map's geometry.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Refinement {
    /// Samples outside the map's extent, dropped.
    pub samples_outside_dropped: usize,
    /// Vehicle tracks kept (with at least two samples inside the extent).
    pub vehicle_tracks: usize,
    /// Of those, the tracks that follow one of the map's movements (within 6 m on average, in
    /// driving order).
    pub matched_tracks: usize,
    /// Movements no track follows, by id.
    pub unconfirmed_movements: Vec<String>,
}

/// `recording` cut to `geometry`'s extent (tracks left with fewer than two samples dropped), and
/// `geometry` with each movement's `support` counted from its vehicle tracks.
pub fn confirm_movements(mut geometry: SiteGeometry, mut recording: Recording) -> (SiteGeometry, Recording, Refinement) {
    let points = geometry.movements.iter().flat_map(|m| m.polyline.iter());
    let (lo, hi) = points.fold(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    let margin = crate::baselines::MAX_MATCH_DISTANCE_M;
    let inside =
        |s: &crate::data::Sample| (lo[0] - margin..=hi[0] + margin).contains(&s.x_m) && (lo[1] - margin..=hi[1] + margin).contains(&s.y_m);
    let before: usize = recording.tracks.iter().map(|t| t.samples.len()).sum();
    for track in &mut recording.tracks {
        track.samples.retain(inside);
    }
    recording.tracks.retain(|t| t.samples.len() >= 2);
    let after: usize = recording.tracks.iter().map(|t| t.samples.len()).sum();
    let mut support = vec![0usize; geometry.movements.len()];
    let vehicles: Vec<_> = recording.tracks.iter().filter(|t| t.class.is_vehicle()).collect();
    for track in &vehicles {
        if let Some(m) = crate::baselines::assign_movement(&geometry, &track.samples) {
            let k = geometry.movements.iter().position(|x| x.id == m.id).expect("assigned from these movements");
            support[k] += 1;
        }
    }
    let (vehicle_tracks, matched_tracks) = (vehicles.len(), support.iter().sum());
    let mut unconfirmed_movements = Vec::new();
    for (m, s) in geometry.movements.iter_mut().zip(support) {
        m.support = s;
        if s == 0 {
            unconfirmed_movements.push(m.id.clone());
        }
    }
    (geometry, recording, Refinement { samples_outside_dropped: before - after, vehicle_tracks, matched_tracks, unconfirmed_movements })
}
