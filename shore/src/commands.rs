//! Operator commands: check, audit-log, publish on `seatrack/<robot_id>/cmd`, and
//! wait for the robot's `CommandAck` on `seatrack/<robot_id>/ack` (or time out).
//!
//! **Invariant:** a command is written to the audit log (as `pending`) before it is
//! published, and its row gets the ack, the timeout, or a late ack from backfill.
//! Nothing is published for a user whose role cannot command.
//! **Invariant:** an ack completes a command only when it comes from the robot the
//! command was sent to (waiters and audit rows are keyed by `(robot_id, command_id)`).

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use seatrack_common::keys::{RobotId, Topic};
use seatrack_common::time::now_us;
use seatrack_common::wire::{self, Command, CommandAck, CommandAction, RejectReason};
use tokio::sync::oneshot;
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

use crate::auth::{RateLimiter, User};
use crate::events::Events;
use crate::fleet::{Fleet, FleetEvent};
use crate::metrics::Metrics;
use crate::role::Role;
use crate::store::{CommandAnswer, CommandOutcome, CommandRecord, Store, StoreError};

/// How long the shore waits for an ack by default.
pub const DEFAULT_ACK_TIMEOUT: Duration = Duration::from_secs(3);

/// Why a command was not answered.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error("user {username} ({role}) may not command robots")]
    Forbidden { username: String, role: Role },
    #[error("too many commands: retry in {retry_after:?}")]
    RateLimited { retry_after: Duration },
    #[error("robot {0} is not known to this shore")]
    UnknownRobot(RobotId),
    #[error("robot {0} is offline")]
    Offline(RobotId),
    #[error("invalid command: {detail}")]
    Invalid {
        reason: RejectReason,
        detail: String,
    },
    #[error("robot {robot_id} did not acknowledge command {command_id} within {timeout:?}")]
    Timeout {
        robot_id: RobotId,
        command_id: String,
        timeout: Duration,
    },
    #[error("cannot publish the command: {0}")]
    Publish(#[source] zenoh::Error),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The command path: audit log, publishing, the acks awaited, the per-user rate
/// limit. Shared by the API (which issues) and ingest (which hands it acks).
pub struct Commands {
    session: zenoh::Session,
    store: Store,
    fleet: Arc<Fleet>,
    metrics: Arc<Metrics>,
    events: Events,
    /// Commands in flight, waiting for their acks, by `(robot_id, command_id)`.
    pending: Mutex<HashMap<(RobotId, String), oneshot::Sender<CommandAck>>>,
    /// Commands whose wait ended without their ack, whose late ack is recorded.
    unanswered: Mutex<Unanswered>,
    ack_timeout: Duration,
    limiter: RateLimiter,
}

impl Commands {
    pub fn new(
        session: zenoh::Session,
        store: Store,
        fleet: Arc<Fleet>,
        metrics: Arc<Metrics>,
        events: Events,
        ack_timeout: Duration,
        limiter: RateLimiter,
    ) -> Commands {
        Commands {
            session,
            store,
            fleet,
            metrics,
            events,
            pending: Mutex::new(HashMap::new()),
            unanswered: Mutex::new(Unanswered::default()),
            ack_timeout,
            limiter,
        }
    }

    /// An ack that arrived live on `robot_id`'s key: handed to `robot_id`'s command
    /// waiting for it, or else, late (its command's wait ended without it, one of the
    /// last [`MAX_UNANSWERED`]), recorded in the audit log. Any other ack answers no
    /// command this shore is waiting on and is counted
    /// (`zenoh_refused{reason="unmatched_ack"}`) without touching the fleet log, so
    /// a robot that floods forged acks costs a map lookup each, and the ack queue
    /// that every robot shares drains at once. (An ack that comes after a shore
    /// restart, or past the last 4096, still completes its audit entry through
    /// backfill, from the robot's journal.)
    pub async fn on_ack(&self, robot_id: &RobotId, ack: CommandAck) {
        let key = (robot_id.clone(), ack.command_id.clone());
        let waiter = self
            .pending
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&key);
        let ack = match waiter {
            Some(waiter) => match waiter.send(ack) {
                Ok(()) => return,
                // The waiter gave up just now: record it as a late ack.
                Err(ack) => ack,
            },
            None => {
                let late = self
                    .unanswered
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .remove(&key);
                if !late {
                    self.metrics.count_zenoh_refused("unmatched_ack");
                    return;
                }
                ack
            }
        };
        match self.store.record_ack(&ack).await {
            Ok(true) => {}
            // No command of this robot awaits it: forged, or an answer repeated.
            Ok(false) => self.metrics.count_zenoh_refused("unmatched_ack"),
            Err(error) => {
                warn!(robot_id = %robot_id, command_id = %ack.command_id, %error, "cannot record a late ack")
            }
        }
    }

    fn register(&self, robot_id: &RobotId, command_id: &str) -> Waiter<'_> {
        let (sender, ack) = oneshot::channel();
        let key = (robot_id.clone(), command_id.to_owned());
        self.pending
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(key.clone(), sender);
        Waiter {
            commands: self,
            key,
            ack,
        }
    }

    /// Commands in flight, waiting for their acks.
    pub fn awaiting(&self) -> usize {
        self.pending.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Sends `action` to `robot_id` on behalf of `user` and waits for the ack.
    pub async fn issue(
        &self,
        user: &User,
        robot_id: &RobotId,
        action: CommandAction,
    ) -> Result<CommandAck, CommandError> {
        let kind = action_type(&action);
        // Every attempt counts against its user's rate, refused ones too: each
        // refusal below is a fleet event (a row, and a message to every viewer).
        if let Err(retry_after) = self.limiter.check(&user.username, Instant::now()) {
            self.metrics.count_command("rate_limited");
            return Err(CommandError::RateLimited { retry_after });
        }
        if !user.role.can_command() {
            self.metrics.count_command("forbidden");
            warn!(username = %user.username, role = %user.role, robot_id = %robot_id, action = kind, "command refused: role may not command");
            // An event of a robot the fleet knows; one naming any other id is
            // only counted and logged.
            if self.fleet.is_online(robot_id).is_some() {
                self.events
                    .emit(FleetEvent::new(
                        Some(robot_id.clone()),
                        now_us(),
                        "command_refused",
                        format!(
                            "{} ({}) may not command: {kind} not sent",
                            user.username, user.role
                        ),
                    ))
                    .await;
            }
            return Err(CommandError::Forbidden {
                username: user.username.clone(),
                role: user.role,
            });
        }
        match self.fleet.is_online(robot_id) {
            None => return Err(CommandError::UnknownRobot(robot_id.clone())),
            Some(false) => return Err(CommandError::Offline(robot_id.clone())),
            Some(true) => {}
        }
        let command = Command {
            robot_id: robot_id.clone(),
            command_id: uuid::Uuid::new_v4().to_string(),
            issued_by: user.username.clone(),
            issued_at_us: now_us(),
            action,
        };
        command
            .validate()
            .map_err(|rejection| CommandError::Invalid {
                reason: rejection.reason,
                detail: rejection.detail,
            })?;
        let action_json = serde_json::to_string(&command.action).unwrap_or_default();
        self.store
            .insert_command(&CommandRecord {
                command_id: command.command_id.clone(),
                robot_id: robot_id.to_string(),
                issued_by: user.username.clone(),
                issued_at_us: command.issued_at_us,
                action_type: kind.to_owned(),
                action: action_json.clone(),
                answer: CommandAnswer::pending(),
            })
            .await?;

        let mut waiter = self.register(robot_id, &command.command_id);
        // Zenoh's put runs on the calling thread, and with `Block` it waits while the
        // link is congested (up to Zenoh's `wait_before_close`, 5 s): on the blocking
        // pool, so a congested robot link never holds a runtime worker, and the
        // HTTP and dispatch tasks behind it.
        let session = self.session.clone();
        let key = robot_id.key(Topic::Cmd).to_string();
        let payload = wire::encode(&command);
        let published = tokio::task::spawn_blocking(move || {
            session
                .put(key, payload)
                .congestion_control(CongestionControl::Block)
                .priority(Priority::InteractiveHigh)
                .wait()
        })
        .await
        .unwrap_or_else(|joined| Err(format!("the publishing task failed: {joined}").into()));
        if let Err(error) = published {
            drop(waiter);
            self.store
                .complete_command(
                    robot_id.as_str(),
                    &command.command_id,
                    &CommandAnswer::timeout("not published"),
                )
                .await?;
            return Err(CommandError::Publish(error));
        }
        info!(username = %user.username, robot_id = %robot_id, command_id = %command.command_id, action = kind, "command sent");

        let ack = match tokio::time::timeout(self.ack_timeout, &mut waiter.ack).await {
            Ok(Ok(ack)) => ack,
            _ => {
                drop(waiter);
                self.metrics.count_command(CommandOutcome::Timeout.as_str());
                self.store
                    .complete_command(
                        robot_id.as_str(),
                        &command.command_id,
                        &CommandAnswer::timeout("no ack within the timeout"),
                    )
                    .await?;
                self.events
                    .emit(FleetEvent::new(
                        Some(robot_id.clone()),
                        now_us(),
                        "command",
                        format!(
                            "{} sent {kind} ({action_json}): no ack within {:?}",
                            user.username, self.ack_timeout
                        ),
                    ))
                    .await;
                return Err(CommandError::Timeout {
                    robot_id: robot_id.clone(),
                    command_id: command.command_id,
                    timeout: self.ack_timeout,
                });
            }
        };
        // The waiter got the ack that `robot_id` sent for this command.
        self.store.record_ack(&ack).await?;
        let answer = CommandAnswer::from_ack(&ack);
        self.metrics.count_command(answer.outcome.as_str());
        self.events
            .emit(FleetEvent::new(
                Some(robot_id.clone()),
                now_us(),
                "command",
                format!("{} sent {kind} ({action_json}): {answer}", user.username),
            ))
            .await;
        Ok(ack)
    }
}

/// A command's entry in [`Commands`]' pending map while `issue` waits for its ack.
/// Dropped, it leaves the map: after the ack, the timeout, a failed publish, or an
/// `issue` future dropped mid-wait (its HTTP client went away), which before left
/// the entry for good when no ack came.
struct Waiter<'a> {
    commands: &'a Commands,
    key: (RobotId, String),
    ack: oneshot::Receiver<CommandAck>,
}

impl Drop for Waiter<'_> {
    fn drop(&mut self) {
        let unanswered = self
            .commands
            .pending
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&self.key)
            .is_some();
        // Still waiting: no ack came, so a late one is to be recorded.
        if unanswered {
            self.commands
                .unanswered
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(self.key.clone());
        }
    }
}

/// Most commands remembered as unanswered (their late ack recorded live); the
/// oldest is forgotten past it.
pub const MAX_UNANSWERED: usize = 4096;

/// The last [`MAX_UNANSWERED`] commands whose wait ended without their ack. A key
/// is inserted once at most (a command's id is a fresh UUID, and its `Waiter` drops
/// once), so a key answered early is left in `order` to age out with the rest.
#[derive(Default)]
struct Unanswered {
    keys: HashSet<(RobotId, String)>,
    /// The keys in the order they were inserted.
    order: VecDeque<(RobotId, String)>,
}

impl Unanswered {
    fn insert(&mut self, key: (RobotId, String)) {
        self.keys.insert(key.clone());
        self.order.push_back(key);
        if self.order.len() > MAX_UNANSWERED
            && let Some(oldest) = self.order.pop_front()
        {
            self.keys.remove(&oldest);
        }
    }

    /// Whether `key` was unanswered (it is not any more).
    fn remove(&mut self, key: &(RobotId, String)) -> bool {
        self.keys.remove(key)
    }
}

/// The name of an action in the audit log.
pub fn action_type(action: &CommandAction) -> &'static str {
    match action {
        CommandAction::SelectTrack { .. } => "select_track",
        CommandAction::SelectRegion { .. } => "select_region",
        CommandAction::Release => "release",
        CommandAction::Stop => "stop",
        CommandAction::Resume => "resume",
        CommandAction::SetMode { .. } => "set_mode",
        CommandAction::SetStream { .. } => "set_stream",
    }
}
