//! Signal heads: which links each logged group shows, its labels in the site's convention, and its log.

use std::collections::{BTreeMap, BTreeSet};

use super::net::{LinkKind, Net};
use crate::benchmark::sites::{Labels, SiteSpec};
use crate::data::{CanonicalSignal, SignalChange, SignalLog, SignalMapping};

pub(super) struct HeadDef {
    pub(super) group: String,
    pub(super) links: Vec<usize>,
    protected: bool,
    fya: bool,
}

pub(super) fn heads(spec: &SiteSpec, net: &Net) -> Vec<HeadDef> {
    let mut out: Vec<HeadDef> = spec
        .heads
        .iter()
        .map(|h| {
            let links: Vec<usize> = net
                .links
                .iter()
                .filter_map(|(&i, l)| match l {
                    LinkKind::Vehicle { entry, exit, .. } if h.movements.iter().any(|m| m.0 == entry && m.1 == exit) => Some(i),
                    _ => None,
                })
                .collect();
            let group = match spec.labels {
                Labels::SumoLetters => links.first().map(|i| i.to_string()).unwrap_or_default(),
                _ => h.group.to_string(),
            };
            HeadDef { group, links, protected: h.protected, fya: h.fya }
        })
        .filter(|h| !h.links.is_empty())
        .collect();
    out.sort_by_key(|h| (h.group.parse::<usize>().unwrap_or(usize::MAX), h.group.clone()));
    out
}

fn head_label(labels: Labels, head: &HeadDef, letters: &[u8]) -> &'static str {
    let any = |c: u8| head.links.iter().any(|&i| letters[i] == c);
    let state = if any(b'G') {
        CanonicalSignal::ProtectedGreen
    } else if any(b'g') {
        CanonicalSignal::PermissiveGreen
    } else if any(b'y') {
        CanonicalSignal::Yellow
    } else {
        CanonicalSignal::Red
    };
    match (labels, state) {
        (Labels::SumoLetters, CanonicalSignal::ProtectedGreen) => "G",
        (Labels::SumoLetters, CanonicalSignal::PermissiveGreen) => "g",
        (Labels::SumoLetters, CanonicalSignal::Yellow) => "y",
        (Labels::SumoLetters, _) => "r",
        (Labels::SindCodes, CanonicalSignal::ProtectedGreen | CanonicalSignal::PermissiveGreen) => "1",
        (Labels::SindCodes, CanonicalSignal::Yellow) => "3",
        (Labels::SindCodes, _) => "0",
        (Labels::Nema, CanonicalSignal::ProtectedGreen) => "G",
        (Labels::Nema, CanonicalSignal::PermissiveGreen) => {
            if head.fya {
                "FYA"
            } else {
                "G"
            }
        }
        (Labels::Nema, CanonicalSignal::Yellow) => "Y",
        (Labels::Nema, _) => "R",
    }
}

pub(super) fn mapping_for(labels: Labels, heads: &[HeadDef]) -> SignalMapping {
    use CanonicalSignal::*;
    match labels {
        Labels::SumoLetters => SignalMapping::sumo_letters(),
        Labels::SindCodes => {
            let mut m = SignalMapping::sind_codes();
            for h in heads.iter().filter(|h| h.protected) {
                m.groups.insert(h.group.clone(), [("1".to_string(), ProtectedGreen)].into_iter().collect());
            }
            m
        }
        Labels::Nema => {
            let mut m = SignalMapping {
                default: [("R", Red), ("Y", Yellow), ("G", ProtectedGreen), ("FYA", PermissiveGreen)]
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect(),
                groups: BTreeMap::new(),
            };
            for h in heads.iter().filter(|h| !h.protected) {
                m.groups.insert(h.group.clone(), [("G".to_string(), PermissiveGreen)].into_iter().collect());
            }
            m
        }
    }
}

/// Head logs on the recording clock (`t - start`), over `[start, end)`; the state in force at
/// `start` is the first change, at 0.
pub(super) fn head_logs(labels: Labels, heads: &[HeadDef], links: &[SignalLog], start: f64, end: f64) -> Vec<SignalLog> {
    let times: BTreeSet<i64> = links
        .iter()
        .flat_map(|l| l.changes.iter().map(|c| (c.t_s * 10.0).round() as i64))
        .filter(|&t| (t as f64) / 10.0 > start && (t as f64) / 10.0 < end)
        .chain(std::iter::once((start * 10.0).round() as i64))
        .collect();
    let mut out: Vec<SignalLog> = heads.iter().map(|h| SignalLog { group_id: h.group.clone(), changes: Vec::new() }).collect();
    for &t10 in &times {
        let t = t10 as f64 / 10.0;
        let letters: Vec<u8> = links.iter().map(|l| l.raw_state_at(t + 1e-6).and_then(|s| s.bytes().next()).unwrap_or(b'r')).collect();
        for (log, h) in out.iter_mut().zip(heads) {
            let label = head_label(labels, h, &letters);
            if log.changes.last().map(|c| c.raw_state != label).unwrap_or(true) {
                let rt = ((t - start) * 10.0).round() / 10.0;
                log.changes.push(SignalChange { t_s: rt, raw_state: label.to_string() });
            }
        }
    }
    out
}
