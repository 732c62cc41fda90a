//! SAE J2735 SPaT in JSON: the JPO ODE encoding and the GeoJSON converter's ProcessedSpat, and
//! the J2735 `MovementPhaseState` enumeration with its canonical table (also used by the TAF-BW
//! signal CSV, [`super::interaction_signals`]).
//!
//! A file holds one message object, a JSON array of messages, or JSON Lines (one message per
//! line, as ODE topics are dumped); each message is recognised by its shape:
//!
//! - **ODE** (`{metadata, payload}`): `payload.data.intersectionStateList.intersectionStatelist[]`,
//!   each with `states.movementList[]` of `{signalGroup, state_time_speed.movementEventList[]}`;
//! - **ProcessedSpat** (`{messageType: "SPAT", states, ...}`): `states[]` of
//!   `{signalGroup, stateTimeSpeed[]}`.
//!
//! Each `signalGroup` becomes one signal log, `group_id` = the number as text (MAP's
//! `connectsTo[].signalGroup` uses the same numbers). The state is the movement's first event
//! (J2735 lists the current state first, then predictions); its raw state is the enumeration's
//! ASN.1 name ([`MovementPhaseState::name`]), whatever spelling the file used.
//!
//! # Time
//!
//! - ODE: `IntersectionState.moy` (minute of the year) + `timeStamp` (DSecond, milliseconds within
//!   the minute), in the year that puts the instant nearest to `metadata.odeReceivedAt`. The
//!   ODE samples carry `moy: null`; then the minute is taken from `odeReceivedAt`: the instant
//!   `timeStamp` ms into a minute that is nearest to `odeReceivedAt`. Without a `timeStamp` (null,
//!   or ≥ 61000: 65535 is "unavailable"), the instant is `odeReceivedAt`. The message-level
//!   `payload.data.timeStamp` is not used (the samples hold a placeholder 0 there).
//! - ProcessedSpat: `utcTimeStamp` (the converter's own moy + timeStamp), else `odeReceivedAt`.
//!
//! # Errors
//!
//! An unknown enumeration value, a missing field, a `signalGroup` 0 (J2735's "not available"),
//! messages of two different intersections, or a contradiction at one instant: each names the
//! file, the message (as the row: its 0-based index in the file) and the JSON path inside it.

use std::fmt;
use std::path::Path;

use serde::Deserialize;
use serde::de::{self, Deserializer, Visitor};
use serde_json::Value;

use super::clock::{self, US_PER_S};
use super::signals::{Epoch, SameTime, SignalImport, StateEvent, build_logs, mapping_of};
use super::{CanonicalSignal, ImportError, Location, SignalMapping};

/// J2735 `MovementPhaseState` (DSRC ASN.1, values 0–9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MovementPhaseState {
    /// 0: unavailable (unknown or error).
    Unavailable,
    /// 1: dark (unlit).
    Dark,
    /// 2: flashing red: stop, then proceed when safe.
    StopThenProceed,
    /// 3: steady red: stop and remain.
    StopAndRemain,
    /// 4: red-yellow before a green (not used in the US).
    PreMovement,
    /// 5: permissive green: proceed, yielding to conflicting traffic.
    PermissiveMovementAllowed,
    /// 6: protected green.
    ProtectedMovementAllowed,
    /// 7: yellow after a permissive green.
    PermissiveClearance,
    /// 8: yellow after a protected green.
    ProtectedClearance,
    /// 9: flashing yellow: proceed with caution, conflicting traffic may be present.
    CautionConflictingTraffic,
}

impl MovementPhaseState {
    /// Every value, in enumeration order (index = the J2735 code).
    pub const ALL: [MovementPhaseState; 10] = [
        MovementPhaseState::Unavailable,
        MovementPhaseState::Dark,
        MovementPhaseState::StopThenProceed,
        MovementPhaseState::StopAndRemain,
        MovementPhaseState::PreMovement,
        MovementPhaseState::PermissiveMovementAllowed,
        MovementPhaseState::ProtectedMovementAllowed,
        MovementPhaseState::PermissiveClearance,
        MovementPhaseState::ProtectedClearance,
        MovementPhaseState::CautionConflictingTraffic,
    ];

    /// The ASN.1 name, the raw state stored in signal logs.
    pub fn name(self) -> &'static str {
        match self {
            MovementPhaseState::Unavailable => "unavailable",
            MovementPhaseState::Dark => "dark",
            MovementPhaseState::StopThenProceed => "stop-Then-Proceed",
            MovementPhaseState::StopAndRemain => "stop-And-Remain",
            MovementPhaseState::PreMovement => "pre-Movement",
            MovementPhaseState::PermissiveMovementAllowed => "permissive-Movement-Allowed",
            MovementPhaseState::ProtectedMovementAllowed => "protected-Movement-Allowed",
            MovementPhaseState::PermissiveClearance => "permissive-clearance",
            MovementPhaseState::ProtectedClearance => "protected-clearance",
            MovementPhaseState::CautionConflictingTraffic => "caution-Conflicting-Traffic",
        }
    }

    /// The value of an ASN.1 name in any spelling the encodings use (`protected-Movement-Allowed`,
    /// `PROTECTED_MOVEMENT_ALLOWED`, any case, `-` or `_`), or of its code `0`–`9`.
    pub fn parse(text: &str) -> Option<MovementPhaseState> {
        let text = text.trim();
        if let Ok(code) = text.parse::<u64>() {
            return Self::from_code(code);
        }
        let squash = |s: &str| -> String { s.chars().filter(|c| *c != '-' && *c != '_').map(|c| c.to_ascii_lowercase()).collect() };
        let wanted = squash(text);
        Self::ALL.into_iter().find(|s| squash(s.name()) == wanted)
    }

    /// The value of a J2735 code (0–9).
    pub fn from_code(code: u64) -> Option<MovementPhaseState> {
        Self::ALL.get(usize::try_from(code).ok()?).copied()
    }

    /// The canonical state (the table in the module documentation of [`signal_mapping`]).
    pub fn canonical(self) -> CanonicalSignal {
        use CanonicalSignal::*;
        match self {
            MovementPhaseState::Unavailable | MovementPhaseState::Dark => Unknown,
            MovementPhaseState::StopThenProceed | MovementPhaseState::StopAndRemain | MovementPhaseState::PreMovement => Red,
            MovementPhaseState::PermissiveMovementAllowed | MovementPhaseState::CautionConflictingTraffic => PermissiveGreen,
            MovementPhaseState::ProtectedMovementAllowed => ProtectedGreen,
            MovementPhaseState::PermissiveClearance | MovementPhaseState::ProtectedClearance => Yellow,
        }
    }

    /// The message of an unknown value: what was read and what is accepted.
    pub fn unknown_message(value: &str) -> String {
        let names: Vec<&str> = Self::ALL.iter().map(|s| s.name()).collect();
        format!(
            "unknown MovementPhaseState {value:?} (expected one of {}, in any case with - or _, \
             or a code 0–9)",
            names.join(", ")
        )
    }
}

impl<'de> Deserialize<'de> for MovementPhaseState {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = MovementPhaseState;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a J2735 MovementPhaseState name or code")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
                MovementPhaseState::parse(v).ok_or_else(|| E::custom(MovementPhaseState::unknown_message(v)))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
                MovementPhaseState::from_code(v).ok_or_else(|| E::custom(MovementPhaseState::unknown_message(&v.to_string())))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
                Err(E::custom(MovementPhaseState::unknown_message(&v.to_string())))
            }
        }
        d.deserialize_any(V)
    }
}

/// The J2735 table, for every group:
///
/// | MovementPhaseState | canonical |
/// | --- | --- |
/// | protected-Movement-Allowed | protected_green |
/// | permissive-Movement-Allowed | permissive_green |
/// | caution-Conflicting-Traffic (flashing yellow: go after yielding) | permissive_green |
/// | permissive-clearance, protected-clearance | yellow |
/// | stop-And-Remain, stop-Then-Proceed, pre-Movement | red |
/// | dark, unavailable | unknown |
pub fn signal_mapping() -> SignalMapping {
    mapping_of(MovementPhaseState::ALL.map(|s| (s.name(), s.canonical())))
}

// ---------------------------------------------------------------------------------- wire types

#[derive(Deserialize)]
struct OdeSpat {
    metadata: OdeMetadata,
    payload: OdePayload,
}

#[derive(Deserialize)]
struct OdeMetadata {
    #[serde(rename = "odeReceivedAt")]
    ode_received_at: String,
}

#[derive(Deserialize)]
struct OdePayload {
    data: OdeSpatData,
}

#[derive(Deserialize)]
struct OdeSpatData {
    #[serde(rename = "intersectionStateList")]
    intersection_state_list: OdeIntersectionStateList,
}

#[derive(Deserialize)]
struct OdeIntersectionStateList {
    #[serde(rename = "intersectionStatelist")]
    intersections: Vec<OdeIntersectionState>,
}

#[derive(Deserialize)]
struct OdeIntersectionState {
    id: OdeIntersectionId,
    #[serde(default)]
    moy: Option<u32>,
    #[serde(rename = "timeStamp", default)]
    time_stamp: Option<u32>,
    states: OdeMovementList,
}

#[derive(Deserialize)]
struct OdeIntersectionId {
    #[serde(default)]
    region: Option<u32>,
    id: u32,
}

#[derive(Deserialize)]
struct OdeMovementList {
    #[serde(rename = "movementList")]
    movements: Vec<OdeMovementState>,
}

#[derive(Deserialize)]
struct OdeMovementState {
    #[serde(rename = "signalGroup")]
    signal_group: u32,
    state_time_speed: OdeMovementEventList,
}

#[derive(Deserialize)]
struct OdeMovementEventList {
    #[serde(rename = "movementEventList")]
    events: Vec<MovementEvent>,
}

#[derive(Deserialize)]
struct MovementEvent {
    #[serde(rename = "eventState")]
    event_state: MovementPhaseState,
}

#[derive(Deserialize)]
struct ProcessedSpat {
    #[serde(rename = "odeReceivedAt", default)]
    ode_received_at: Option<String>,
    #[serde(rename = "utcTimeStamp", default)]
    utc_time_stamp: Option<String>,
    #[serde(default)]
    region: Option<u32>,
    #[serde(rename = "intersectionId", default)]
    intersection_id: Option<u32>,
    states: Vec<ProcessedMovement>,
}

#[derive(Deserialize)]
struct ProcessedMovement {
    #[serde(rename = "signalGroup")]
    signal_group: u32,
    #[serde(rename = "stateTimeSpeed")]
    state_time_speed: Vec<MovementEvent>,
}

// ------------------------------------------------------------------------------------- reading

/// Reads a SPaT JSON file (see the module documentation) into one log per signal group with
/// [`signal_mapping`].
pub fn read_spat(path: &Path, epoch: Epoch) -> Result<SignalImport, ImportError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ImportError::unreadable(&name, e))?;
    spat_from_slice(&name, &bytes, epoch)
}

/// As [`read_spat`], from bytes; `source` names them in errors.
pub fn spat_from_slice(source: &str, bytes: &[u8], epoch: Epoch) -> Result<SignalImport, ImportError> {
    let mut messages: Vec<(String, Value)> = Vec::new();
    for value in serde_json::Deserializer::from_slice(bytes).into_iter::<Value>() {
        let value = value.map_err(|e| ImportError::invalid(Location::file_row(source, messages.len()), format!("malformed JSON: {e}")))?;
        match value {
            Value::Array(items) => messages.extend(items.into_iter().enumerate().map(|(i, v)| (format!("$[{i}]"), v))),
            other => messages.push(("$".to_string(), other)),
        }
    }
    let mut events = Vec::new();
    let mut intersection: Option<(u32, u32, usize)> = None;
    for (row, (root, message)) in messages.iter().enumerate() {
        let at = || Location::file_row(source, row);
        let decoded =
            decode_message(message).map_err(|(path, e)| ImportError::invalid(at(), format!("message {row} at {root}{path}: {e}")))?;
        for state in decoded {
            if let Some(id) = state.intersection {
                match intersection {
                    None => intersection = Some((id.0, id.1, row)),
                    Some((region, i, first)) if (region, i) != id => {
                        return Err(ImportError::invalid(
                            at(),
                            format!(
                                "message {row} is of intersection {}/{} but message {first} of \
                                 {region}/{i}: one site is one intersection",
                                id.0, id.1
                            ),
                        ));
                    }
                    Some(_) => {}
                }
            }
            for (path, group, phase) in state.movements {
                if group == 0 {
                    return Err(ImportError::invalid(
                        at(),
                        format!("message {row} at {root}{path}: signalGroup 0 means \"not available\""),
                    ));
                }
                let group_id = group.to_string();
                events.push(StateEvent { at: Location::row(source, &group_id, row), group_id, t_us: state.t_us, raw_state: phase.name() });
            }
        }
    }
    build_logs(source, events, SameTime::Contradiction, epoch, signal_mapping())
}

/// One intersection's states in one message.
struct DecodedState {
    /// `(region, id)`, when the message says.
    intersection: Option<(u32, u32)>,
    /// Microseconds since 1970-01-01T00:00 UTC.
    t_us: i64,
    /// The movements' current states.
    movements: Vec<Movement>,
}

/// A decoding failure: `(JSON path below the message, what is wrong)`.
type Failure = (String, String);

/// `(JSON path of the signalGroup, signalGroup, current state)` of one movement.
type Movement = (String, u32, MovementPhaseState);

/// Decodes an ODE or ProcessedSpat message.
fn decode_message(message: &Value) -> Result<Vec<DecodedState>, Failure> {
    let has = |key: &str| message.get(key).is_some();
    if has("payload") {
        let ode: OdeSpat = typed(message)?;
        let received = instant(&ode.metadata.ode_received_at, ".metadata.odeReceivedAt")?;
        let list = ".payload.data.intersectionStateList.intersectionStatelist";
        ode.payload
            .data
            .intersection_state_list
            .intersections
            .into_iter()
            .enumerate()
            .map(|(i, s)| -> Result<DecodedState, Failure> {
                let movements = s
                    .states
                    .movements
                    .into_iter()
                    .enumerate()
                    .map(|(m, mv)| -> Result<Movement, Failure> {
                        let path = format!("{list}[{i}].states.movementList[{m}]");
                        let first = mv
                            .state_time_speed
                            .events
                            .first()
                            .ok_or_else(|| (format!("{path}.state_time_speed.movementEventList"), "is empty".to_string()))?;
                        Ok((format!("{path}.signalGroup"), mv.signal_group, first.event_state))
                    })
                    .collect::<Result<_, _>>()?;
                Ok(DecodedState {
                    intersection: Some((s.id.region.unwrap_or(0), s.id.id)),
                    t_us: ode_instant(received, s.moy, s.time_stamp),
                    movements,
                })
            })
            .collect()
    } else if has("states") {
        let p: ProcessedSpat = typed(message)?;
        let t_us = match (&p.utc_time_stamp, &p.ode_received_at) {
            (Some(t), _) => instant(t, ".utcTimeStamp")?,
            (None, Some(t)) => instant(t, ".odeReceivedAt")?,
            (None, None) => return Err((String::new(), "neither utcTimeStamp nor odeReceivedAt".into())),
        };
        let movements = p
            .states
            .into_iter()
            .enumerate()
            .map(|(m, mv)| -> Result<Movement, Failure> {
                let path = format!(".states[{m}]");
                let first = mv.state_time_speed.first().ok_or_else(|| (format!("{path}.stateTimeSpeed"), "is empty".to_string()))?;
                Ok((format!("{path}.signalGroup"), mv.signal_group, first.event_state))
            })
            .collect::<Result<_, _>>()?;
        let intersection = p.intersection_id.map(|id| (p.region.unwrap_or(0), id));
        Ok(vec![DecodedState { intersection, t_us, movements }])
    } else {
        Err((String::new(), "neither an ODE SPaT record ({metadata, payload}) nor a ProcessedSpat ({states, ...})".into()))
    }
}

/// Deserialises `value` as `T`, reporting the JSON path of a failure.
fn typed<T: serde::de::DeserializeOwned>(value: &Value) -> Result<T, Failure> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let path = if path == "." { String::new() } else { format!(".{path}") };
        (path, e.into_inner().to_string())
    })
}

/// A date-time field, in microseconds since 1970-01-01T00:00 UTC.
fn instant(text: &str, path: &str) -> Result<i64, Failure> {
    clock::parse_datetime_us(text).ok_or_else(|| (path.to_string(), format!("{text:?} is not an ISO-8601 date-time")))
}

/// The instant of an ODE intersection state (see the module documentation).
fn ode_instant(received_us: i64, moy: Option<u32>, dsecond_ms: Option<u32>) -> i64 {
    const MINUTE_US: i64 = 60 * US_PER_S;
    let Some(ms) = dsecond_ms.filter(|&ms| ms < 61_000) else { return received_us };
    let ms_us = i64::from(ms) * 1000;
    let nearest = |candidates: [i64; 3]| candidates.into_iter().min_by_key(|t| (t - received_us).abs()).expect("three candidates");
    match moy.filter(|&m| m < 527_040) {
        Some(m) => {
            let year = clock::year_of(received_us);
            nearest(
                [year - 1, year, year + 1].map(|y| clock::days_from_civil(y, 1, 1) * 86_400 * US_PER_S + i64::from(m) * MINUTE_US + ms_us),
            )
        }
        None => {
            let minute = received_us.div_euclid(MINUTE_US) * MINUTE_US;
            nearest([-1, 0, 1].map(|k| minute + k * MINUTE_US + ms_us))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_in_every_spelling_and_map_as_documented() {
        use CanonicalSignal::*;
        for (text, want) in [
            ("PROTECTED_MOVEMENT_ALLOWED", MovementPhaseState::ProtectedMovementAllowed),
            ("protected-Movement-Allowed", MovementPhaseState::ProtectedMovementAllowed),
            ("stop_and_remain", MovementPhaseState::StopAndRemain),
            ("9", MovementPhaseState::CautionConflictingTraffic),
        ] {
            assert_eq!(MovementPhaseState::parse(text), Some(want), "{text}");
        }
        assert_eq!(MovementPhaseState::parse("GREEN"), None);
        assert_eq!(MovementPhaseState::parse("10"), None);
        let m = signal_mapping();
        let table = [
            ("protected-Movement-Allowed", ProtectedGreen),
            ("permissive-Movement-Allowed", PermissiveGreen),
            ("permissive-clearance", Yellow),
            ("protected-clearance", Yellow),
            ("stop-And-Remain", Red),
            ("stop-Then-Proceed", Red),
            ("pre-Movement", Red),
            ("dark", Unknown),
            ("unavailable", Unknown),
        ];
        for (raw, want) in table {
            assert_eq!(m.canonical("1", raw), want, "{raw}");
        }
    }

    #[test]
    fn ode_time_resolves_the_minute_and_the_year() {
        let received = clock::parse_datetime_us("2022-10-18T23:02:53.824251Z").unwrap();
        // DSecond 35176 → 23:02:35.176 (18.6 s before receipt; 23:03:35.176 is 41 s after).
        assert_eq!(ode_instant(received, None, Some(35_176)), clock::parse_datetime_us("2022-10-18T23:02:35.176Z").unwrap());
        // DSecond 59000 → 23:02:59 (5.2 s after receipt; 23:01:59 is 54.8 s before).
        assert_eq!(ode_instant(received, None, Some(59_000)), clock::parse_datetime_us("2022-10-18T23:02:59Z").unwrap());
        assert_eq!(ode_instant(received, None, Some(65_535)), received);
        // moy 0 received on 31 December belongs to the next year.
        let dec31 = clock::parse_datetime_us("2022-12-31T23:59:59.5Z").unwrap();
        assert_eq!(ode_instant(dec31, Some(0), Some(500)), clock::parse_datetime_us("2023-01-01T00:00:00.5Z").unwrap());
        // 18 October 2022 is day 290 of the year (0-based): moy = 290·1440 + 23·60 + 2.
        let moy = 290 * 1440 + 23 * 60 + 2;
        assert_eq!(ode_instant(received, Some(moy), Some(35_176)), clock::parse_datetime_us("2022-10-18T23:02:35.176Z").unwrap());
    }
}
