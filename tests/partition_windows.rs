//! Properties of chronological partitions, eligible windows and the balanced sampler.

use std::collections::{BTreeMap, HashSet};

use phaseshift::data::partition::{PartitionSpec, Split, partition};
use phaseshift::data::windows::{
    BalancedPool, EVAL_HORIZON_STEPS, HISTORY_STEPS, Mixture, TRAIN_FUTURE_STEPS, Window, count_eligible_windows, eligible_windows,
};
use phaseshift::data::{AgentClass, DT_S, Recording, Sample, Track};
use proptest::prelude::*;

/// A track from (start step, run lengths with gaps between them).
fn track(id: usize, start_step: i64, runs: &[(usize, usize)], class: AgentClass) -> Track {
    let mut samples = Vec::new();
    let mut step = start_step;
    for &(len, gap) in runs {
        for _ in 0..len {
            samples.push(Sample { t_s: step as f64 * DT_S, x_m: step as f64, y_m: 0.0, heading_rad: Some(0.0), speed_mps: Some(10.0) });
            step += 1;
        }
        step += gap as i64;
    }
    Track { id: format!("t{id}"), class, samples }
}

fn recording_strategy() -> impl Strategy<Value = Recording> {
    let one_track = (0i64..30_000, prop::collection::vec((1usize..150, 1usize..20), 1..4), any::<bool>());
    prop::collection::vec(one_track, 1..60).prop_map(|tracks| Recording {
        site_id: "prop".into(),
        tracks: tracks
            .iter()
            .enumerate()
            .map(|(i, (start, runs, ped))| {
                let class = if *ped { AgentClass::Pedestrian } else { AgentClass::Car };
                track(i, *start, runs, class)
            })
            .collect(),
        signals: vec![],
        signal_mapping: Default::default(),
    })
}

fn window_span_s(track: &Track, w: &Window, future: usize) -> (f64, f64) {
    let first = w.history().start;
    let last = w.future(future).end - 1;
    (track.samples[first].t_s, track.samples[last].t_s)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// No window of one partition overlaps another partition in time or in track.
    #[test]
    fn windows_of_different_partitions_never_overlap(rec in recording_strategy()) {
        let parts = partition(&rec, &PartitionSpec::default());
        let mut owner: BTreeMap<String, Split> = BTreeMap::new();
        let mut spans: Vec<(Split, f64, f64)> = Vec::new();
        for part in &parts.parts {
            for t in &part.recording.tracks {
                prop_assert!(owner.insert(t.id.clone(), part.split).is_none(), "track {} in two partitions", t.id);
            }
            for future in [TRAIN_FUTURE_STEPS].into_iter().chain(EVAL_HORIZON_STEPS) {
                for w in eligible_windows(&part.recording, future) {
                    let t = &part.recording.tracks[w.track as usize];
                    let (a, b) = window_span_s(t, &w, future);
                    prop_assert!(part.interval.contains(a) && part.interval.contains(b),
                        "window [{a}, {b}] outside {:?} {:?}", part.split, part.interval);
                    spans.push((part.split, a, b));
                }
            }
        }
        for (i, p) in parts.parts.iter().enumerate() {
            for q in &parts.parts[i + 1..] {
                prop_assert!(p.interval.end_s <= q.interval.start_s, "intervals overlap");
            }
        }
        for (split, a, b) in &spans {
            for other in parts.parts.iter().filter(|p| p.split != *split) {
                prop_assert!(!(other.interval.contains(*a) || other.interval.contains(*b)));
            }
        }
        let kept: usize = parts.parts.iter().map(|p| p.recording.tracks.len()).sum();
        prop_assert_eq!(kept + parts.dropped_tracks, rec.tracks.len());
    }

    /// Every eligible window has a full, gap-free history and future of vehicle samples.
    #[test]
    fn eligible_windows_are_contiguous(rec in recording_strategy(), future in prop::sample::select(vec![20usize, 50, 100])) {
        let windows = eligible_windows(&rec, future);
        prop_assert_eq!(windows.len(), count_eligible_windows(&rec, future));
        for w in &windows {
            let t = &rec.tracks[w.track as usize];
            prop_assert!(t.class.is_vehicle());
            let idx: Vec<usize> = w.history().chain(w.future(future)).collect();
            prop_assert_eq!(idx.len(), HISTORY_STEPS + future);
            for pair in idx.windows(2) {
                prop_assert_eq!(t.samples[pair[1]].step(), t.samples[pair[0]].step() + 1);
            }
        }
        let unique: HashSet<_> = windows.iter().collect();
        prop_assert_eq!(unique.len(), windows.len());
    }

    /// Draws are prefixes: a smaller draw is contained in every larger draw; the same seeds
    /// give the same order whatever order the pool was listed in.
    #[test]
    fn sampler_nests_and_is_deterministic(rec in recording_strategy(), seed in any::<u64>(), a in 0usize..500, b in 0usize..500) {
        let windows = eligible_windows(&rec, TRAIN_FUTURE_STEPS);
        let pool = BalancedPool::new("s7", windows.clone(), seed);
        let mut reversed = windows.clone();
        reversed.reverse();
        let again = BalancedPool::new("s7", reversed, seed);
        let (small, large) = (a.min(b).min(pool.len()), a.max(b).min(pool.len()));
        prop_assert_eq!(pool.draw(large).unwrap(), again.draw(large).unwrap());
        prop_assert_eq!(&pool.draw(large).unwrap()[..small], pool.draw(small).unwrap());
        let mut sorted = pool.draw(pool.len()).unwrap().to_vec();
        sorted.sort();
        let mut original = windows;
        original.sort();
        prop_assert_eq!(sorted, original, "a permutation of the pool, without replacement");
        prop_assert!(pool.draw(pool.len() + 1).is_err());
    }
}

fn pool_of(site: &str, n: usize, seed: u64) -> BalancedPool {
    let windows = (0..n as u32).map(|k| Window { track: k / 100, anchor: 19 + k % 100 }).collect();
    BalancedPool::new(site, windows, seed)
}

#[test]
fn site_seeds_differ_by_site_and_global_seed() {
    let a = pool_of("s7", 1000, 1);
    let b = pool_of("s8", 1000, 1);
    let c = pool_of("s7", 1000, 2);
    assert_ne!(a.draw(20).unwrap(), b.draw(20).unwrap());
    assert_ne!(a.draw(20).unwrap(), c.draw(20).unwrap());
}

#[test]
fn composition_sweep_mixtures_nest() {
    let sites = ["s7", "s8", "s9", "s10", "s22"];
    let pools: Vec<BalancedPool> = sites.iter().map(|s| pool_of(s, 5000, 42)).collect();
    let sweep = [
        [1.0, 0.0, 0.0, 0.0, 0.0],
        [0.8, 0.05, 0.05, 0.05, 0.05],
        [0.6, 0.1, 0.1, 0.1, 0.1],
        [0.4, 0.15, 0.15, 0.15, 0.15],
        [0.2, 0.2, 0.2, 0.2, 0.2],
    ];
    let draws: Vec<BTreeMap<String, Vec<Window>>> = sweep
        .iter()
        .map(|shares| {
            let mix = Mixture { budget: 2000, shares: sites.iter().zip(shares).map(|(s, x)| (s.to_string(), *x)).collect() };
            let drawn = mix.draw(&pools).unwrap();
            assert_eq!(drawn.iter().map(|(_, w)| w.len()).sum::<usize>(), 2000);
            drawn.into_iter().map(|(s, w)| (s.to_string(), w.to_vec())).collect()
        })
        .collect();
    // A site's windows in a mixture with a smaller share are a prefix of those with a larger.
    for site in sites {
        let mut by_size: Vec<&Vec<Window>> = draws.iter().filter_map(|d| d.get(site)).collect();
        by_size.sort_by_key(|w| w.len());
        for pair in by_size.windows(2) {
            assert_eq!(&pair[1][..pair[0].len()], &pair[0][..], "site {site} draws do not nest");
        }
    }
    assert_eq!(draws[1]["s7"].len(), 1600);
    assert_eq!(draws[1]["s22"].len(), 100);
}
