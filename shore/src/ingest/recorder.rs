//! Frame recording on its own task: one frame per robot at most every
//! `record_frames_every`, written under the frames directory and indexed in the
//! fleet log, the oldest deleted beyond `record_frames_max_bytes`. Frames are handed
//! over without waiting, so a slow disk never holds up ingest: a recorder that is
//! behind drops the frame and counts it.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use seatrack_common::keys::RobotId;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tracing::warn;

use super::options::IngestOptions;
use super::queue::{self, Queued};
use crate::fleet::Frame;
use crate::store::{FrameRecord, Store, StoreError};

/// Frames waiting for the recorder task (a few seconds of every robot at 2 fps).
pub const RECORD_QUEUE: usize = 256;
/// Bytes of the frames waiting for the recorder or being written: 256 frames of
/// 256 KiB, or 7 of the wire's largest.
pub const RECORD_QUEUE_BYTES: usize = 64 << 20;

/// Why a frame was not recorded.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("frame_seq {0} out of range")]
    FrameSeq(u64),
    #[error("{path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the writing task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The recorder: what is due, the queue to its task, the bytes on disk.
pub struct Recorder {
    store: Store,
    every: Option<Duration>,
    max_bytes: u64,
    frames_dir: PathBuf,
    queue: queue::Sender<Arc<Frame>>,
    state: Mutex<RecorderState>,
}

#[derive(Default)]
struct RecorderState {
    last_recorded: HashMap<RobotId, i64>,
    total_bytes: u64,
    /// Frames not recorded because the recorder was behind.
    dropped: u64,
}

impl Recorder {
    /// The recorder and the queue its task ([`Recorder::run`]) drains.
    pub fn new(
        store: Store,
        options: &IngestOptions,
    ) -> (Recorder, mpsc::Receiver<Queued<Arc<Frame>>>) {
        let (queue, receiver) = queue::channel(RECORD_QUEUE, RECORD_QUEUE_BYTES);
        let recorder = Recorder {
            store,
            every: options.record_frames_every,
            max_bytes: options.record_frames_max_bytes,
            frames_dir: options.frames_dir.clone(),
            queue,
            state: Mutex::default(),
        };
        (recorder, receiver)
    }

    fn state(&self) -> MutexGuard<'_, RecorderState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Reads the bytes already recorded (at start).
    pub async fn load_total(&self) -> Result<(), StoreError> {
        let total = self.store.frames_bytes().await?;
        self.state().total_bytes = total;
        Ok(())
    }

    /// Hands the frame to the recorder task if its robot is due a recording; never
    /// waits (a recorder that is behind loses the frame, counted).
    pub fn offer(&self, frame: Arc<Frame>) {
        let Some(every) = self.every else {
            return;
        };
        let mut state = self.state();
        let last = state.last_recorded.get(&frame.meta.robot_id).copied();
        let every_us = i64::try_from(every.as_micros()).unwrap_or(i64::MAX);
        // Paced by the shore's own clock: a robot's capture times are whatever its
        // clock (or an attacker) says, and must neither stop the recording (a clock
        // stepped back) nor speed it up.
        if last.is_some_and(|last| frame.received_at_us.saturating_sub(last) < every_us) {
            return;
        }
        state
            .last_recorded
            .insert(frame.meta.robot_id.clone(), frame.received_at_us);
        let robot_id = frame.meta.robot_id.clone();
        let bytes = frame.jpeg.len();
        if self.queue.try_send(frame, bytes).is_err() {
            state.dropped += 1;
            if state.dropped.is_power_of_two() {
                warn!(%robot_id, dropped = state.dropped, "frame recorder is behind; frames not recorded");
            }
        }
    }

    /// The recorder task: records what is queued until shutdown, then what was
    /// queued before it.
    pub async fn run(
        &self,
        mut frames: mpsc::Receiver<Queued<Arc<Frame>>>,
        stop: CancellationToken,
    ) {
        loop {
            let frame = tokio::select! {
                _ = stop.cancelled() => break,
                frame = frames.recv() => frame,
            };
            let Some(frame) = frame else { break };
            self.record_logged(&frame.item).await;
        }
        while let Ok(frame) = frames.try_recv() {
            self.record_logged(&frame.item).await;
        }
    }

    async fn record_logged(&self, frame: &Frame) {
        if let Err(error) = self.record(frame).await {
            warn!(robot_id = %frame.meta.robot_id, %error, "cannot record frame");
        }
    }

    async fn record(&self, frame: &Frame) -> Result<(), RecordError> {
        let frame_seq = i64::try_from(frame.meta.frame_seq)
            .map_err(|_| RecordError::FrameSeq(frame.meta.frame_seq))?;
        let relative = format!(
            "{}/{}-{}.jpg",
            frame.meta.robot_id, frame.meta.captured_at_us, frame.meta.frame_seq
        );
        let path = self.frames_dir.join(&relative);
        let record = FrameRecord {
            robot_id: frame.meta.robot_id.to_string(),
            captured_at_us: frame.meta.captured_at_us,
            frame_seq,
            path: relative,
            size_bytes: frame.jpeg.len() as i64,
            received_at_us: frame.received_at_us,
        };
        self.store
            .touch_robot(&frame.meta.robot_id, frame.received_at_us)
            .await?;
        // Indexed first: a frame the robot already sent under this capture time and
        // frame_seq (a repeat, or an attacker's) keeps its file, and adds nothing to
        // the bytes counted against the cap.
        if !self.store.insert_frame(&record).await? {
            return Ok(());
        }
        let jpeg = frame.jpeg.clone();
        let write_path = path.clone();
        let written = tokio::task::spawn_blocking(move || {
            if let Some(parent) = write_path.parent() {
                std::fs::create_dir_all(parent)?;
            }
            std::fs::write(&write_path, &jpeg)
        })
        .await;
        let written = match written {
            Ok(Ok(())) => Ok(()),
            Ok(Err(source)) => Err(RecordError::Write { path, source }),
            Err(join) => Err(RecordError::Task(join)),
        };
        if let Err(error) = written {
            self.store.delete_frame(&record).await?;
            return Err(error);
        }
        let over = {
            let mut state = self.state();
            state.total_bytes += frame.jpeg.len() as u64;
            state.total_bytes > self.max_bytes
        };
        if over {
            self.enforce_cap().await?;
        }
        Ok(())
    }

    async fn enforce_cap(&self) -> Result<(), StoreError> {
        // The count kept here is a hint: retention deletes frames without telling
        // it. Before deleting anything, take the true total from the index.
        self.load_total().await?;
        loop {
            if self.state().total_bytes <= self.max_bytes {
                return Ok(());
            }
            let oldest = self.store.oldest_frames(64).await?;
            if oldest.is_empty() {
                self.state().total_bytes = 0;
                return Ok(());
            }
            for frame in oldest {
                self.store.delete_frame(&frame).await?;
                let _ = tokio::fs::remove_file(self.frames_dir.join(&frame.path)).await;
                let mut state = self.state();
                state.total_bytes = state.total_bytes.saturating_sub(frame.size_bytes as u64);
                if state.total_bytes <= self.max_bytes {
                    return Ok(());
                }
            }
        }
    }
}
