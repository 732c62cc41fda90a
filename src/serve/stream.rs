//! Prediction streams without HTTP: the live buffers a dashboard posts a site's observations
//! into ([`super::live`]) and, per (site, rate, horizon, samples), one task that predicts for all
//! its subscribers.
//!
//! * A task predicts at most `rate_hz` times a second, and only when the buffer changed since
//!   its last prediction, through the same core as `/v1/predict` ([`Core::predict`], routed but
//!   not kept open for an outcome). A tick that comes while the previous prediction still runs
//!   is skipped. The task stops when its last subscriber goes.
//! * Backpressure: each subscriber has its own queue of [`StreamConfig::queue_capacity`]
//!   updates (shared, not copied). A subscriber whose queue is full when an update comes is
//!   dropped: it gets a last `dropped` event with the reason and its stream ends; nothing is
//!   buffered for it beyond its queue.
//! * The server-sent-events adapter is `server::stream`; the documentation `docs/streaming.md`.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{Notify, mpsc, watch};
use utoipa::ToSchema;

use super::core::{Core, ErrorDetail, PredictResponse, ServeError, Serving};
use super::live::{self, FeedState, LiveScene, Observations, SiteFeed};
use super::predict::{MAX_HORIZON_STEPS, MAX_SAMPLES};
use crate::registry::SiteRecord;

/// Most sites with a live buffer; a post for another site is 503 unless a buffer has had no
/// post for [`LIVE_FEED_IDLE`], which it then replaces.
pub const MAX_LIVE_SITES: usize = 32;
/// A buffer with no post for this long may be replaced by another site's.
pub const LIVE_FEED_IDLE: Duration = Duration::from_secs(300);
/// Most stream subscribers at once (503 beyond).
pub const MAX_SUBSCRIBERS: usize = 256;
/// Most prediction tasks at once, one per (site, rate, horizon, samples) (503 beyond).
pub const MAX_STREAM_TASKS: usize = 32;
/// Bounds and default of `rate_hz`: updates a second at most (10 Hz is the data's rate).
pub const RATE_HZ: (f64, f64, f64) = (0.2, 10.0, 2.0);
/// Default horizon of a stream, steps (5 s).
pub const DEFAULT_HORIZON_STEPS: u32 = 50;
/// Default samples per target of a stream.
pub const DEFAULT_SAMPLES: u32 = 6;

/// How streams queue and keep alive.
#[derive(Debug, Clone, Copy)]
pub struct StreamConfig {
    /// Updates a subscriber may leave unread before it is dropped (at least 1).
    pub queue_capacity: usize,
    /// Interval of keep-alive comments on a quiet stream.
    pub keep_alive: Duration,
}

impl Default for StreamConfig {
    fn default() -> Self {
        StreamConfig { queue_capacity: 8, keep_alive: Duration::from_secs(15) }
    }
}

/// The live buffers and the prediction tasks of every site.
pub struct Streams {
    core: Arc<Core>,
    predict_deadline: Duration,
    config: StreamConfig,
    feeds: Mutex<HashMap<String, (Instant, SiteFeed)>>,
    hubs: Mutex<HashMap<HubKey, Arc<Hub>>>,
    subscribers: AtomicUsize,
    shutdown: watch::Sender<bool>,
}

/// What a prediction task serves: the site and the stream's parameters.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct HubKey {
    site_id: String,
    rate_mhz: u32,
    horizon_steps: u32,
    samples: u32,
}

/// One prediction task's subscribers and its latest update (sent first to a newcomer).
pub struct Hub {
    key: HubKey,
    subscribers: Mutex<Vec<mpsc::Sender<Arc<Message>>>>,
    latest: Mutex<Option<Arc<Message>>>,
    left: Notify,
}

/// One event of a stream, serialised once for all its subscribers.
#[derive(Debug)]
pub struct Message {
    /// `prediction`, `waiting`, `error` or `dropped`.
    pub event: &'static str,
    /// The update's tick (none for `dropped`).
    pub id: Option<u64>,
    /// The event's data, JSON.
    pub data: String,
    /// Whether the stream ends after it.
    pub last: bool,
}

/// A stream's parameters as a query string gives them, each optional.
#[derive(Debug, Clone, Copy, Default)]
pub struct StreamQuery<'a> {
    /// `rate_hz`.
    pub rate_hz: Option<&'a str>,
    /// `horizon_steps`.
    pub horizon_steps: Option<&'a str>,
    /// `samples`.
    pub samples: Option<&'a str>,
}

/// One subscriber's stream: its first event's data, then its updates, until it is dropped.
pub struct Subscription {
    /// The `subscribed` event's data.
    pub first: Subscribed,
    /// The updates, the task's latest one first; the channel closes after a `last` one.
    pub updates: mpsc::Receiver<Arc<Message>>,
    /// Leaves the task when dropped.
    pub leave: Leave,
}

/// Ends a subscription's share of its task when dropped (the client went).
pub struct Leave(Arc<Hub>);

impl Drop for Leave {
    fn drop(&mut self) {
        self.0.left.notify_one();
    }
}

/// A `prediction` event's data: the `/v1/predict` answer for the buffer's current vehicles,
/// with the buffer time it describes.
#[derive(Debug, Serialize, ToSchema)]
pub struct LiveUpdate {
    /// The update's number in its task (also the event's `id`).
    pub tick: u64,
    /// The buffer's clock the prediction describes, seconds (each target's trajectory starts
    /// after its own last sample).
    pub buffer_end_s: Option<f64>,
    /// Current vehicles left out by the cap of 16 targets (the farthest from the site's stop
    /// lines), predicted as context only.
    pub omitted_targets: Vec<String>,
    /// Current vehicles the prediction refused (a stopped vehicle without `heading_rad`, whose
    /// heading cannot be derived), kept as context.
    pub skipped_targets: Vec<SkippedTarget>,
    /// The prediction, as `POST /v1/predict` answers it.
    #[serde(flatten)]
    pub prediction: PredictResponse,
}

/// A current vehicle the prediction refused, and why.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SkippedTarget {
    /// The track's id.
    pub id: String,
    /// The field the prediction named (`targets[j]…` of the request built from the buffer).
    pub field: String,
    /// Why.
    pub message: String,
}

/// A `waiting` event's data: the buffer changed but holds no vehicle to predict.
#[derive(Debug, Serialize, ToSchema)]
pub struct LiveWaiting {
    /// The update's number in its task.
    pub tick: u64,
    /// The buffer's clock, seconds.
    pub buffer_end_s: Option<f64>,
    /// Why nothing is predicted.
    pub reason: String,
    /// Current vehicles the prediction refused.
    pub skipped_targets: Vec<SkippedTarget>,
}

/// An `error` event's data: this update failed (the stream goes on).
#[derive(Debug, Serialize, ToSchema)]
pub struct LiveError {
    /// The update's number in its task.
    pub tick: u64,
    /// The buffer's clock, seconds.
    pub buffer_end_s: Option<f64>,
    /// What `/v1/predict` would have answered.
    pub error: ErrorDetail,
}

/// The `subscribed` event's data, the first of every stream.
#[derive(Debug, Serialize, ToSchema)]
pub struct Subscribed {
    /// The site.
    pub site_id: String,
    /// Most updates a second.
    pub rate_hz: f64,
    /// Generated steps per prediction.
    pub horizon_steps: u32,
    /// Samples per target.
    pub samples: u32,
    /// Updates this subscriber may leave unread before it is dropped.
    pub queue_capacity: usize,
    /// Seconds between keep-alive comments on a quiet stream.
    pub keep_alive_s: f64,
    /// The buffer now.
    pub feed: FeedState,
}

/// The `dropped` event's data, the last of a stream the server ends.
#[derive(Debug, Serialize, ToSchema)]
pub struct Dropped {
    /// `slow_consumer` (its queue was full when an update came) or `shutdown`.
    pub reason: &'static str,
    /// Explanation.
    pub message: String,
}

/// Text `v` of query parameter `name` as a number within `[lo, hi]`, `default` when absent.
fn query_number<T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy>(
    v: Option<&str>,
    name: &str,
    (lo, hi, default): (T, T, T),
) -> Result<T, ServeError> {
    let Some(v) = v else { return Ok(default) };
    v.trim()
        .parse::<T>()
        .ok()
        .filter(|x| *x >= lo && *x <= hi)
        .ok_or_else(|| ServeError::Invalid { field: name.into(), message: format!("must be a number {lo}–{hi} (got {v:?})") })
}

impl Streams {
    /// No buffers and no tasks yet; tasks predict through `core` within `predict_deadline`.
    pub fn new(core: Arc<Core>, config: StreamConfig, predict_deadline: Duration) -> Self {
        let config = StreamConfig { queue_capacity: config.queue_capacity.max(1), ..config };
        Streams {
            core,
            predict_deadline,
            config,
            feeds: Mutex::new(HashMap::new()),
            hubs: Mutex::new(HashMap::new()),
            subscribers: AtomicUsize::new(0),
            shutdown: watch::channel(false).0,
        }
    }

    /// Ends every stream (a `dropped` event with reason `shutdown`) and refuses new ones: the
    /// server's graceful shutdown would otherwise wait on them for ever.
    pub fn close(&self) {
        self.shutdown.send_replace(true);
    }

    /// How often a quiet stream carries a keep-alive.
    pub fn keep_alive(&self) -> Duration {
        self.config.keep_alive
    }

    /// Adds `posted` to the buffer of the ready site `site_id`.
    pub async fn post(&self, site_id: &str, posted: Observations) -> Result<FeedState, ServeError> {
        self.core.registry().ready_site(site_id, "id").await?;
        let mut feeds = self.feeds.lock().expect("live feeds");
        if !feeds.contains_key(site_id) && feeds.len() >= MAX_LIVE_SITES {
            let idle =
                feeds.iter().filter(|(_, (at, _))| at.elapsed() >= LIVE_FEED_IDLE).min_by_key(|(_, (at, _))| *at).map(|(id, _)| id.clone());
            match idle {
                Some(id) => {
                    feeds.remove(&id);
                }
                None => {
                    return Err(ServeError::Unavailable {
                        code: "live_capacity",
                        message: format!("{MAX_LIVE_SITES} sites have a live buffer posted to in the last {} s", LIVE_FEED_IDLE.as_secs()),
                        retry_after_s: 60,
                    });
                }
            }
        }
        let (at, feed) = feeds.entry(site_id.to_string()).or_insert_with(|| (Instant::now(), SiteFeed::default()));
        let state = match feed.accept(site_id, posted) {
            Ok(state) => state,
            Err(e) => {
                if feed.version() == 0 {
                    // A site's first post was refused: hold no empty buffer for it.
                    feeds.remove(site_id);
                }
                return Err(e.into());
            }
        };
        *at = Instant::now();
        metrics::counter!("phaseshift_live_samples_total").increment(state.samples_added as u64);
        metrics::gauge!("phaseshift_live_sites").set(feeds.len() as f64);
        Ok(state)
    }

    /// `site_id`'s buffer now.
    fn feed_state(&self, site_id: &str) -> FeedState {
        let feeds = self.feeds.lock().expect("live feeds");
        feeds.get(site_id).map(|(_, f)| f.state(site_id)).unwrap_or_else(|| SiteFeed::default().state(site_id))
    }

    /// The version of `site_id`'s buffer (0 without one).
    fn version(&self, site_id: &str) -> u64 {
        self.feeds.lock().expect("live feeds").get(site_id).map_or(0, |(_, f)| f.version())
    }

    /// The buffer's version and clock and, when a vehicle is current, the scene to predict.
    fn scene(&self, key: &HubKey, anchor: [f64; 2]) -> (u64, Option<f64>, Option<LiveScene>) {
        let feeds = self.feeds.lock().expect("live feeds");
        match feeds.get(&key.site_id) {
            None => (0, None, None),
            Some((_, feed)) => {
                let scene = feed.scene(&key.site_id, key.horizon_steps, key.samples, anchor);
                (feed.version(), feed.buffer_end_s(), scene)
            }
        }
    }

    /// Subscribes to the ready site `site_id`'s predictions with the parameters `query` gives
    /// (422 naming one out of range): the `subscribed` event's data and the updates of the task
    /// for the site and parameters, started if need be, its latest update first.
    pub async fn subscribe(self: &Arc<Self>, site_id: &str, query: StreamQuery<'_>) -> Result<Subscription, ServeError> {
        let rate_hz = query_number(query.rate_hz, "rate_hz", RATE_HZ)?;
        let horizon_steps = query_number(query.horizon_steps, "horizon_steps", (1, MAX_HORIZON_STEPS, DEFAULT_HORIZON_STEPS))?;
        let samples = query_number(query.samples, "samples", (1, MAX_SAMPLES, DEFAULT_SAMPLES))?;
        self.core.registry().ready_site(site_id, "id").await?;
        let rate_mhz = (rate_hz * 1000.0).round() as u32;
        let key = HubKey { site_id: site_id.to_string(), rate_mhz, horizon_steps, samples };
        let (hub, updates) = self.join(key)?;
        let first = Subscribed {
            site_id: site_id.to_string(),
            rate_hz: rate_mhz as f64 / 1000.0,
            horizon_steps,
            samples,
            queue_capacity: self.config.queue_capacity,
            keep_alive_s: self.config.keep_alive.as_secs_f64(),
            feed: self.feed_state(site_id),
        };
        Ok(Subscription { first, updates, leave: Leave(hub) })
    }

    /// A new subscriber of `key`'s task (started if need be), with the task's latest update
    /// queued first.
    fn join(self: &Arc<Self>, key: HubKey) -> Result<(Arc<Hub>, mpsc::Receiver<Arc<Message>>), ServeError> {
        let unavailable = |code, message: String| ServeError::Unavailable { code, message, retry_after_s: 5 };
        if *self.shutdown.borrow() {
            return Err(unavailable("shutting_down", "the server is shutting down".into()));
        }
        let mut hubs = self.hubs.lock().expect("stream hubs");
        if self.subscribers.load(Ordering::SeqCst) >= MAX_SUBSCRIBERS {
            return Err(unavailable("too_many_subscribers", format!("{MAX_SUBSCRIBERS} streams are open")));
        }
        let hub = match hubs.get(&key) {
            Some(hub) => hub.clone(),
            None => {
                if hubs.len() >= MAX_STREAM_TASKS {
                    return Err(unavailable(
                        "too_many_streams",
                        format!("{MAX_STREAM_TASKS} streams with distinct sites or parameters are running: share one"),
                    ));
                }
                let hub =
                    Arc::new(Hub { key: key.clone(), subscribers: Mutex::new(Vec::new()), latest: Mutex::new(None), left: Notify::new() });
                hubs.insert(key, hub.clone());
                metrics::gauge!("phaseshift_stream_tasks").set(hubs.len() as f64);
                tokio::spawn(run(self.clone(), hub.clone()));
                hub
            }
        };
        let (tx, rx) = mpsc::channel(self.config.queue_capacity + 1);
        let mut subscribers = hub.subscribers.lock().expect("hub subscribers");
        if let Some(latest) = hub.latest.lock().expect("hub latest").clone() {
            let _ = tx.try_send(latest);
        }
        subscribers.push(tx);
        let n = self.subscribers.fetch_add(1, Ordering::SeqCst) + 1;
        metrics::gauge!("phaseshift_stream_subscribers").set(n as f64);
        Ok((hub.clone(), rx))
    }

    /// Counts `n` subscribers gone.
    fn gone(&self, n: usize) {
        if n > 0 {
            let left = self.subscribers.fetch_sub(n, Ordering::SeqCst) - n;
            metrics::gauge!("phaseshift_stream_subscribers").set(left as f64);
        }
    }

    /// Forgets `hub`'s closed subscribers; when none is left, retires the hub (under the hubs'
    /// lock, so that no newcomer joins a task that ends) and says so.
    fn retire_if_empty(&self, hub: &Hub) -> bool {
        let mut hubs = self.hubs.lock().expect("stream hubs");
        let mut subscribers = hub.subscribers.lock().expect("hub subscribers");
        let before = subscribers.len();
        subscribers.retain(|tx| !tx.is_closed());
        self.gone(before - subscribers.len());
        if !subscribers.is_empty() {
            return false;
        }
        hubs.remove(&hub.key);
        metrics::gauge!("phaseshift_stream_tasks").set(hubs.len() as f64);
        true
    }

    /// Queues `message` for each of `hub`'s subscribers; one whose queue is full gets the last
    /// `dropped` event instead (its channel keeps one place for it) and is forgotten.
    fn send(&self, hub: &Hub, message: Arc<Message>) {
        let mut subscribers = hub.subscribers.lock().expect("hub subscribers");
        *hub.latest.lock().expect("hub latest") = Some(message.clone());
        metrics::counter!("phaseshift_stream_updates_total", "event" => message.event).increment(1);
        let queue = self.config.queue_capacity;
        let before = subscribers.len();
        subscribers.retain(|tx| {
            if tx.is_closed() {
                return false;
            }
            if tx.capacity() > 1 {
                let _ = tx.try_send(message.clone());
                metrics::counter!("phaseshift_stream_events_sent_total", "event" => message.event).increment(1);
                return true;
            }
            let why = format!(
                "slow consumer: {queue} updates unread when update {} came (the queue holds {queue}); reconnect to resume",
                message.id.unwrap_or(0)
            );
            let _ = tx.try_send(dropped("slow_consumer", why));
            metrics::counter!("phaseshift_stream_dropped_total", "reason" => "slow_consumer").increment(1);
            false
        });
        self.gone(before - subscribers.len());
    }

    /// Ends every subscriber of `hub` with `dropped` (`reason`) and retires it.
    fn end_all(&self, hub: &Hub, reason: &'static str, message: &str) {
        let mut hubs = self.hubs.lock().expect("stream hubs");
        let mut subscribers = hub.subscribers.lock().expect("hub subscribers");
        for tx in subscribers.drain(..) {
            if tx.try_send(dropped(reason, message.to_string())).is_ok() {
                metrics::counter!("phaseshift_stream_dropped_total", "reason" => reason).increment(1);
            }
            self.gone(1);
        }
        hubs.remove(&hub.key);
        metrics::gauge!("phaseshift_stream_tasks").set(hubs.len() as f64);
    }
}

fn dropped(reason: &'static str, message: String) -> Arc<Message> {
    let data = serde_json::to_string(&Dropped { reason, message }).expect("serialisable");
    Arc::new(Message { event: "dropped", id: None, data, last: true })
}

fn message<T: Serialize>(event: &'static str, id: u64, body: &T) -> Arc<Message> {
    Arc::new(Message { event, id: Some(id), data: serde_json::to_string(body).expect("serialisable"), last: false })
}

/// The task behind one (site, parameters): predicts on each tick when the buffer changed, and
/// ends when its last subscriber goes or the server shuts down.
async fn run(streams: Arc<Streams>, hub: Arc<Hub>) {
    let period = Duration::from_secs_f64(1000.0 / hub.key.rate_mhz as f64);
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut shutdown = streams.shutdown.subscribe();
    let (mut predicted_version, mut tick) = (0u64, 0u64);
    loop {
        let ticked = tokio::select! {
            _ = ticker.tick() => true,
            _ = hub.left.notified() => false,
            _ = shutdown.wait_for(|stop| *stop) => {
                streams.end_all(&hub, "shutdown", "the server is shutting down; reconnect to another replica or later");
                return;
            }
        };
        if streams.retire_if_empty(&hub) {
            return;
        }
        if !ticked || streams.version(&hub.key.site_id) == predicted_version {
            continue;
        }
        tick += 1;
        let site = match streams.core.registry().ready_site(&hub.key.site_id, "id").await {
            Ok(site) => site,
            Err(e) => {
                predicted_version = streams.version(&hub.key.site_id);
                let error = ServeError::from(e).detail();
                streams.send(&hub, message("error", tick, &LiveError { tick, buffer_end_s: None, error }));
                continue;
            }
        };
        let anchor = site.geometry.as_ref().map_or([0.0, 0.0], live::anchor_of);
        let (version, buffer_end_s, scene) = streams.scene(&hub.key, anchor);
        predicted_version = version;
        let update = match scene {
            None => message("waiting", tick, &waiting(tick, buffer_end_s, Vec::new())),
            Some(scene) => streams.predict(site, scene, tick).await,
        };
        streams.send(&hub, update);
    }
}

fn waiting(tick: u64, buffer_end_s: Option<f64>, skipped_targets: Vec<SkippedTarget>) -> LiveWaiting {
    let reason = format!(
        "no vehicle in the buffer has {} consecutive 10 Hz samples ending within {} s of its newest sample",
        live::MIN_LIVE_HISTORY_SAMPLES,
        live::CURRENT_WITHIN_S
    );
    LiveWaiting { tick, buffer_end_s, reason, skipped_targets }
}

impl Streams {
    /// Predicts `scene` through `/v1/predict`'s core; a target the prediction refuses is moved to
    /// the context and the rest predicted again.
    async fn predict(&self, site: SiteRecord, mut scene: LiveScene, tick: u64) -> Arc<Message> {
        let mut skipped_targets = Vec::new();
        loop {
            if scene.request.targets.is_empty() {
                return message("waiting", tick, &waiting(tick, scene.buffer_end_s, skipped_targets));
            }
            let deadline = Instant::now() + self.predict_deadline;
            match self.core.predict(site.clone(), scene.request.clone(), Serving::Streamed, deadline).await {
                Ok(prediction) => {
                    let update = LiveUpdate {
                        tick,
                        buffer_end_s: scene.buffer_end_s,
                        omitted_targets: std::mem::take(&mut scene.omitted_targets),
                        skipped_targets,
                        prediction,
                    };
                    return message("prediction", tick, &update);
                }
                Err(e) => {
                    let demoted = match &e {
                        ServeError::Invalid { field, .. } => scene.demote(field),
                        _ => None,
                    };
                    match (demoted, e) {
                        (Some(id), ServeError::Invalid { field, message }) => skipped_targets.push(SkippedTarget { id, field, message }),
                        (_, e) => return message("error", tick, &LiveError { tick, buffer_end_s: scene.buffer_end_s, error: e.detail() }),
                    }
                }
            }
        }
    }
}
