//! The batching queue, in the manner of text-embeddings-inference: one bounded queue and one
//! blocking inference thread per loaded checkpoint. The thread takes the oldest request, then
//! keeps collecting until the batch holds `max_batch_targets` targets or `max_wait` has passed
//! since that request arrived, drops requests whose deadline has passed, and rolls the rest out
//! together with [`predict::run_batch`]. A full queue refuses at once (the handler answers 503
//! with `Retry-After`). Inference never runs on the async executor.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::model::PhaseShift;
use crate::serve::predict::{self, Prepared, TargetOutput};

/// Sizes and waits of the queue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchConfig {
    /// Most targets rolled out together.
    pub max_batch_targets: usize,
    /// Longest a request waits for company after it reached the head of the queue.
    pub max_wait: Duration,
    /// Requests waiting per checkpoint before new ones are refused.
    pub queue_capacity: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig { max_batch_targets: 32, max_wait: Duration::from_millis(5), queue_capacity: 64 }
    }
}

/// Why a queued request got no prediction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    /// The queue is full.
    #[error("the prediction queue is full")]
    QueueFull,
    /// The deadline passed before it was served.
    #[error("the request's deadline passed before it was served")]
    DeadlineExceeded,
    /// The model failed.
    #[error("inference failed: {0}")]
    Inference(String),
    /// The inference thread is gone.
    #[error("the inference thread stopped")]
    Stopped,
}

struct Pending {
    prepared: Prepared,
    deadline: Instant,
    reply: oneshot::Sender<Result<Vec<TargetOutput>, BatchError>>,
}

/// The queue of one checkpoint.
pub struct Batcher {
    tx: SyncSender<Pending>,
    depth: Arc<AtomicUsize>,
    checkpoint: String,
}

impl Batcher {
    /// Starts the inference thread of `model` (checkpoint `checkpoint`).
    pub fn start(checkpoint: &str, model: PhaseShift, config: BatchConfig) -> std::io::Result<Batcher> {
        let (tx, rx) = sync_channel(config.queue_capacity);
        let depth = Arc::new(AtomicUsize::new(0));
        let (d, name) = (depth.clone(), checkpoint.to_string());
        std::thread::Builder::new().name(format!("infer-{checkpoint}")).spawn(move || worker(model, rx, config, d, name))?;
        Ok(Batcher { tx, depth, checkpoint: checkpoint.to_string() })
    }

    /// Queues `prepared`; resolves to its prediction, or an error when the queue is full, the
    /// deadline passes first, or inference fails.
    pub async fn predict(&self, prepared: Prepared, deadline: Instant) -> Result<Vec<TargetOutput>, BatchError> {
        let (reply, rx) = oneshot::channel();
        match self.tx.try_send(Pending { prepared, deadline, reply }) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => return Err(BatchError::QueueFull),
            Err(TrySendError::Disconnected(_)) => return Err(BatchError::Stopped),
        }
        let depth = self.depth.fetch_add(1, Ordering::Relaxed) + 1;
        metrics::gauge!("phaseshift_predict_queue_depth", "checkpoint" => self.checkpoint.clone()).set(depth as f64);
        let wait = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(wait, rx).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(BatchError::Stopped),
            Err(_) => Err(BatchError::DeadlineExceeded),
        }
    }
}

fn worker(model: PhaseShift, rx: Receiver<Pending>, config: BatchConfig, depth: Arc<AtomicUsize>, checkpoint: String) {
    let taken = |n: usize| {
        let left = depth.fetch_sub(n, Ordering::Relaxed).saturating_sub(n);
        metrics::gauge!("phaseshift_predict_queue_depth", "checkpoint" => checkpoint.clone()).set(left as f64);
    };
    while let Ok(first) = rx.recv() {
        taken(1);
        let until = Instant::now() + config.max_wait;
        let mut targets = first.prepared.target_count();
        let mut batch = vec![first];
        while targets < config.max_batch_targets {
            let Some(left) = until.checked_duration_since(Instant::now()) else { break };
            match rx.recv_timeout(left) {
                Ok(p) => {
                    taken(1);
                    targets += p.prepared.target_count();
                    batch.push(p);
                }
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        let now = Instant::now();
        let (live, expired): (Vec<Pending>, Vec<Pending>) = batch.into_iter().partition(|p| p.deadline > now && !p.reply.is_closed());
        for p in expired {
            let _ = p.reply.send(Err(BatchError::DeadlineExceeded));
        }
        if live.is_empty() {
            continue;
        }
        metrics::histogram!("phaseshift_predict_batch_size", "checkpoint" => checkpoint.clone()).record(live.len() as f64);
        metrics::histogram!("phaseshift_predict_batch_targets", "checkpoint" => checkpoint.clone()).record(targets as f64);
        let items: Vec<&Prepared> = live.iter().map(|p| &p.prepared).collect();
        let started = Instant::now();
        let results = predict::run_batch(&model, &items);
        metrics::histogram!("phaseshift_predict_inference_seconds", "checkpoint" => checkpoint.clone())
            .record(started.elapsed().as_secs_f64());
        for (p, r) in live.into_iter().zip(results) {
            let _ = p.reply.send(r.map_err(|e| BatchError::Inference(e.to_string())));
        }
    }
}
