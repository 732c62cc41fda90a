//! The JSON form of a [`Recording`], as the API accepts it and as tools exchange it:
//!
//! ```json
//! {"site_id": "s1",
//!  "tracks": [{"id": "7", "class": "car",
//!              "samples": [{"t_s": 0.0, "x_m": 1.0, "y_m": 2.0, "heading_rad": 0.5, "speed_mps": 3.0}]}],
//!  "signals": [{"group_id": "2", "changes": [{"t_s": 0.0, "raw_state": "G"}]}],
//!  "signal_mapping": {"default": {"G": "protected_green"}, "groups": {}}}
//! ```
//!
//! `signals` and `signal_mapping` may be omitted (empty); `heading_rad` and `speed_mps` may be
//! omitted or `null` (a gap). The reader is strict: a field it does not know is an error rather
//! than silently dropped (a misspelt `heading` would otherwise turn every heading into a gap), a
//! class must be one of the six snake-case names, and the result passes [`Recording::validate`].
//!
//! Every error names the source and, where the problem lies inside a track or signal log, the
//! track (its `id`, or `tracks[i]` when the id has not been read yet) and the row (the sample's,
//! or the change's, 0-based index); serde's line and column are in the message. JSON has no NaN
//! or infinity: `NaN` is a syntax error and an overflowing literal such as `1e999` is rejected
//! by the parser as out of range, at the sample it belongs to.

use std::cell::RefCell;
use std::fmt;
use std::path::Path;

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};

use super::{AgentClass, ImportError, Location, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};

/// Parses and validates a recording from JSON text; `source` names it in errors (a file path,
/// or `request`).
pub fn from_json_str(source: &str, text: &str) -> Result<Recording, ImportError> {
    let mut de = serde_json::Deserializer::from_str(text);
    finish(source, parse(source, &mut de))
}

/// As [`from_json_str`], from bytes (an HTTP body); invalid UTF-8 is a located error.
pub fn from_json_slice(source: &str, bytes: &[u8]) -> Result<Recording, ImportError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    finish(source, parse(source, &mut de))
}

/// As [`from_json_str`] without [`Recording::validate`]: for [`super::repair::ingest`] with
/// repair, which drops what breaks the contract and validates the rest. Syntax, unknown fields
/// and unknown classes are still errors.
pub fn from_json_str_unvalidated(source: &str, text: &str) -> Result<Recording, ImportError> {
    let mut de = serde_json::Deserializer::from_str(text);
    build(source, parse(source, &mut de)?)
}

/// As [`from_json_str`], streamed from `reader` (a file), so the text is never held whole.
pub fn from_json_reader(source: &str, reader: impl std::io::Read) -> Result<Recording, ImportError> {
    let mut de = serde_json::Deserializer::from_reader(reader);
    finish(source, parse(source, &mut de))
}

/// Reads, parses and validates a recording from a JSON file.
pub fn from_json_file(path: impl AsRef<Path>) -> Result<Recording, ImportError> {
    let name = path.as_ref().display().to_string();
    let file = std::fs::File::open(path.as_ref()).map_err(|e| ImportError::unreadable(&name, e))?;
    from_json_reader(&name, std::io::BufReader::with_capacity(1 << 16, file))
}

/// Writes the recording as compact JSON (what [`to_json_string`] returns) to `writer`.
pub fn write_json(recording: &Recording, writer: impl std::io::Write) -> std::io::Result<()> {
    serde_json::to_writer(writer, recording).map_err(std::io::Error::other)
}

/// The recording as compact JSON, which [`from_json_str`] reads back to an equal recording.
///
/// The recording is expected to be valid: serde_json writes a non-finite number as `null`,
/// which the reader then rejects.
pub fn to_json_string(recording: &Recording) -> String {
    serde_json::to_string(recording).expect("a recording always serialises")
}

/// As [`to_json_string`], indented for people.
pub fn to_json_string_pretty(recording: &Recording) -> String {
    serde_json::to_string_pretty(recording).expect("a recording always serialises")
}

fn parse<'de, R: serde_json::de::Read<'de>>(source: &str, de: &mut serde_json::Deserializer<R>) -> Result<RecordingWire, ImportError> {
    let cursor = RefCell::new(Cursor::default());
    let wire = RecordingSeed(&cursor).deserialize(&mut *de).and_then(|wire| de.end().map(|()| wire)).map_err(|e| {
        let at = cursor.borrow().location(source);
        let what = match e.classify() {
            serde_json::error::Category::Io => "cannot read JSON",
            serde_json::error::Category::Syntax | serde_json::error::Category::Eof => "malformed JSON",
            serde_json::error::Category::Data => "invalid recording",
        };
        ImportError::invalid(at, format!("{what}: {e}"))
    })?;
    Ok(wire)
}

fn finish(source: &str, wire: Result<RecordingWire, ImportError>) -> Result<Recording, ImportError> {
    let recording = build(source, wire?)?;
    recording.validate(source)?;
    Ok(recording)
}

fn build(source: &str, wire: RecordingWire) -> Result<Recording, ImportError> {
    let mut tracks = Vec::with_capacity(wire.tracks.len());
    for t in wire.tracks {
        let class = AgentClass::ALL.into_iter().find(|c| c.as_str() == t.class).ok_or_else(|| {
            let names: Vec<&str> = AgentClass::ALL.iter().map(|c| c.as_str()).collect();
            ImportError::invalid(
                Location::track(source, &t.id),
                format!("unknown class {:?} (expected one of {})", t.class, names.join(", ")),
            )
        })?;
        tracks.push(Track { id: t.id, class, samples: t.samples });
    }
    Ok(Recording { site_id: wire.site_id, tracks, signals: wire.signals, signal_mapping: wire.signal_mapping })
}

/// Where the parser is, so that a serde error can name the track (or signal group) and row.
#[derive(Default)]
struct Cursor {
    /// `("tracks" | "signals", index, id once read)`
    item: Option<(&'static str, usize, Option<String>)>,
    /// Index of the sample (or change) being read within the current item.
    row: Option<usize>,
}

impl Cursor {
    fn location(&self, source: &str) -> Location {
        match &self.item {
            None => Location::file(source),
            Some((list, index, id)) => Location {
                source: source.to_string(),
                track: Some(id.clone().unwrap_or_else(|| format!("{list}[{index}]"))),
                row: self.row,
            },
        }
    }
}

struct RecordingWire {
    site_id: String,
    tracks: Vec<TrackWire>,
    signals: Vec<SignalLog>,
    signal_mapping: SignalMapping,
}

struct TrackWire {
    id: String,
    class: String,
    samples: Vec<Sample>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SampleWire {
    t_s: f64,
    x_m: f64,
    y_m: f64,
    #[serde(default)]
    heading_rad: Option<f64>,
    #[serde(default)]
    speed_mps: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ChangeWire {
    t_s: f64,
    raw_state: String,
}

/// Sets a struct field once; a repeated key is an error.
fn once<T, E: de::Error>(slot: &mut Option<T>, name: &'static str, value: T) -> Result<(), E> {
    if slot.replace(value).is_some() {
        return Err(E::duplicate_field(name));
    }
    Ok(())
}

const RECORDING_FIELDS: &[&str] = &["site_id", "tracks", "signals", "signal_mapping"];
const TRACK_FIELDS: &[&str] = &["id", "class", "samples"];
const SIGNAL_FIELDS: &[&str] = &["group_id", "changes"];

struct RecordingSeed<'c>(&'c RefCell<Cursor>);

impl<'de> DeserializeSeed<'de> for RecordingSeed<'_> {
    type Value = RecordingWire;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_struct("Recording", RECORDING_FIELDS, self)
    }
}

impl<'de> Visitor<'de> for RecordingSeed<'_> {
    type Value = RecordingWire;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a recording object {site_id, tracks, signals, signal_mapping}")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let (mut site_id, mut tracks, mut signals, mut mapping) = (None, None, None, None);
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "site_id" => once(&mut site_id, "site_id", map.next_value::<String>()?)?,
                "tracks" => {
                    let v = map.next_value_seed(ListSeed { cursor: self.0, list: "tracks" })?;
                    once(&mut tracks, "tracks", v)?
                }
                "signals" => {
                    let v = map.next_value_seed(ListSeed { cursor: self.0, list: "signals" })?;
                    once(&mut signals, "signals", v)?
                }
                "signal_mapping" => once(&mut mapping, "signal_mapping", map.next_value::<SignalMapping>()?)?,
                other => return Err(de::Error::unknown_field(other, RECORDING_FIELDS)),
            }
        }
        let tracks: Vec<Item> = tracks.ok_or_else(|| de::Error::missing_field("tracks"))?;
        Ok(RecordingWire {
            site_id: site_id.ok_or_else(|| de::Error::missing_field("site_id"))?,
            tracks: tracks
                .into_iter()
                .filter_map(|i| match i {
                    Item::Track(t) => Some(t),
                    Item::Signal(_) => None,
                })
                .collect(),
            signals: signals
                .unwrap_or_default()
                .into_iter()
                .filter_map(|i| match i {
                    Item::Signal(s) => Some(s),
                    Item::Track(_) => None,
                })
                .collect(),
            signal_mapping: mapping.unwrap_or_default(),
        })
    }
}

/// An element of `tracks` or `signals`.
enum Item {
    Track(TrackWire),
    Signal(SignalLog),
}

/// The `tracks` or `signals` array, keeping the cursor on the element being read.
struct ListSeed<'c> {
    cursor: &'c RefCell<Cursor>,
    list: &'static str,
}

impl<'de> DeserializeSeed<'de> for ListSeed<'_> {
    type Value = Vec<Item>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ListSeed<'_> {
    type Value = Vec<Item>;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "an array of {}", self.list)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
        loop {
            {
                let mut c = self.cursor.borrow_mut();
                c.item = Some((self.list, out.len(), None));
                c.row = None;
            }
            match seq.next_element_seed(ItemSeed { cursor: self.cursor, list: self.list })? {
                Some(item) => out.push(item),
                None => break,
            }
        }
        *self.cursor.borrow_mut() = Cursor::default();
        Ok(out)
    }
}

/// One track or one signal log.
struct ItemSeed<'c> {
    cursor: &'c RefCell<Cursor>,
    list: &'static str,
}

impl ItemSeed<'_> {
    fn is_track(&self) -> bool {
        self.list == "tracks"
    }
    fn set_id(&self, id: &str) {
        if let Some((_, _, slot)) = &mut self.cursor.borrow_mut().item {
            *slot = Some(id.to_string());
        }
    }
}

impl<'de> DeserializeSeed<'de> for ItemSeed<'_> {
    type Value = Item;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        if self.is_track() {
            d.deserialize_struct("Track", TRACK_FIELDS, self)
        } else {
            d.deserialize_struct("SignalLog", SIGNAL_FIELDS, self)
        }
    }
}

impl<'de> Visitor<'de> for ItemSeed<'_> {
    type Value = Item;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_track() {
            f.write_str("a track object {id, class, samples}")
        } else {
            f.write_str("a signal log object {group_id, changes}")
        }
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let (id_key, fields): (&'static str, &'static [&'static str]) =
            if self.is_track() { ("id", TRACK_FIELDS) } else { ("group_id", SIGNAL_FIELDS) };
        let (mut id, mut class, mut samples, mut changes) = (None, None, None, None);
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                k if k == id_key => {
                    let v: String = map.next_value()?;
                    self.set_id(&v);
                    once(&mut id, id_key, v)?
                }
                "class" if self.is_track() => once(&mut class, "class", map.next_value::<String>()?)?,
                "samples" if self.is_track() => {
                    let v = map.next_value_seed(RowsSeed { cursor: self.cursor, track: true })?;
                    once(&mut samples, "samples", v)?
                }
                "changes" if !self.is_track() => {
                    let v = map.next_value_seed(RowsSeed { cursor: self.cursor, track: false })?;
                    once(&mut changes, "changes", v)?
                }
                other => return Err(de::Error::unknown_field(other, fields)),
            }
        }
        let id = id.ok_or_else(|| de::Error::missing_field(id_key))?;
        if self.is_track() {
            let samples: Rows = samples.ok_or_else(|| de::Error::missing_field("samples"))?;
            Ok(Item::Track(TrackWire {
                id,
                class: class.ok_or_else(|| de::Error::missing_field("class"))?,
                samples: match samples {
                    Rows::Samples(s) => s,
                    Rows::Changes(_) => Vec::new(),
                },
            }))
        } else {
            let changes: Rows = changes.ok_or_else(|| de::Error::missing_field("changes"))?;
            Ok(Item::Signal(SignalLog {
                group_id: id,
                changes: match changes {
                    Rows::Changes(c) => c,
                    Rows::Samples(_) => Vec::new(),
                },
            }))
        }
    }
}

enum Rows {
    Samples(Vec<Sample>),
    Changes(Vec<SignalChange>),
}

/// A track's samples or a log's changes, keeping the cursor on the row being read.
struct RowsSeed<'c> {
    cursor: &'c RefCell<Cursor>,
    track: bool,
}

impl<'de> DeserializeSeed<'de> for RowsSeed<'_> {
    type Value = Rows;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for RowsSeed<'_> {
    type Value = Rows;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.track { "an array of samples" } else { "an array of changes" })
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let cap = seq.size_hint().unwrap_or(0).min(65_536);
        let set_row = |i: usize| self.cursor.borrow_mut().row = Some(i);
        let rows = if self.track {
            let mut out = Vec::with_capacity(cap);
            loop {
                set_row(out.len());
                match seq.next_element::<SampleWire>()? {
                    Some(s) => out.push(Sample { t_s: s.t_s, x_m: s.x_m, y_m: s.y_m, heading_rad: s.heading_rad, speed_mps: s.speed_mps }),
                    None => break,
                }
            }
            Rows::Samples(out)
        } else {
            let mut out = Vec::with_capacity(cap);
            loop {
                set_row(out.len());
                match seq.next_element::<ChangeWire>()? {
                    Some(c) => out.push(SignalChange { t_s: c.t_s, raw_state: c.raw_state }),
                    None => break,
                }
            }
            Rows::Changes(out)
        };
        self.cursor.borrow_mut().row = None;
        Ok(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ONE: &str = r#"{"site_id":"s","tracks":[{"id":"a","class":"car","samples":[
        {"t_s":0.0,"x_m":1,"y_m":2},
        {"t_s":0.1,"x_m":1.5,"y_m":2,"heading_rad":null,"speed_mps":5}]}]}"#;

    #[test]
    fn minimal_document_parses_with_defaults() {
        let r = from_json_str("request", ONE).unwrap();
        assert_eq!(r.site_id, "s");
        assert_eq!(r.tracks[0].samples[1].speed_mps, Some(5.0));
        assert_eq!(r.tracks[0].samples[1].heading_rad, None);
        assert!(r.signals.is_empty());
        assert_eq!(r.signal_mapping, SignalMapping::default());
    }

    #[test]
    fn track_is_named_by_index_until_its_id_is_read() {
        // The id comes after the bad sample: the track is named by its index.
        let text = r#"{"site_id":"s","tracks":[{"class":"car","samples":[{"t_s":"x","x_m":1,"y_m":2}],"id":"a"}]}"#;
        let err = from_json_str("request", text).unwrap_err();
        assert_eq!(err.location().track.as_deref(), Some("tracks[0]"));
        assert_eq!(err.location().row, Some(0));
    }

    #[test]
    fn unknown_field_and_trailing_text_are_rejected() {
        let text = ONE.replace("\"y_m\":2}", "\"y_m\":2,\"heading\":1}");
        let err = from_json_str("request", &text).unwrap_err();
        assert_eq!(err.location(), &Location::row("request", "a", 0));
        assert!(err.to_string().contains("heading"), "{err}");
        let err = from_json_str("request", &format!("{ONE} x")).unwrap_err();
        assert_eq!(err.location(), &Location::file("request"));
        assert!(err.to_string().contains("line"), "{err}");
    }
}
