//! Robots: live state, missions, track history and its export, the latest frame,
//! the MJPEG stream, recorded frames.

use std::collections::BTreeMap;
use std::convert::Infallible;

use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use futures_util::StreamExt;
use seatrack_common::keys::RobotId;
use seatrack_common::wire::{self, TrackUpdate};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::auth::AuthUser;
use super::error::{ApiError, ApiPath, ApiQuery, ErrorBody};
use super::state::AppState;
use crate::fleet::RobotSnapshot;
use crate::store::{Store, TimeRange, TrackRows};

/// Default and largest page of history.
pub const DEFAULT_LIMIT: u32 = 1000;
pub const MAX_LIMIT: u32 = 10_000;
/// Rows per database page while streaming an export.
const EXPORT_PAGE: u32 = 2000;
/// Most bytes of stored track JSON read for one page of history or of an export
/// (`Store::track_page`): 10 000 updates of a few tracks each fit, 10 000 of the
/// wire's largest (1 MiB) would not.
pub const PAGE_BYTES: usize = 16 << 20;

/// `limit` as a list takes it: [`DEFAULT_LIMIT`] when absent, 400 outside 1..[`MAX_LIMIT`].
pub fn checked_limit(limit: Option<u32>) -> Result<u32, ApiError> {
    match limit {
        None => Ok(DEFAULT_LIMIT),
        Some(limit) if (1..=MAX_LIMIT).contains(&limit) => Ok(limit),
        Some(limit) => Err(ApiError::BadRequest(format!(
            "limit must be within 1..{MAX_LIMIT}, not {limit}"
        ))),
    }
}

/// A page size alone.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct LimitQuery {
    /// At most this many items, the newest (default 1000, at most 10000).
    pub limit: Option<u32>,
}

pub fn parse_robot_id(raw: &str) -> Result<RobotId, ApiError> {
    RobotId::new(raw).map_err(|e| ApiError::BadRequest(e.to_string()))
}

/// A time range and page size.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RangeQuery {
    /// Earliest capture time, unix µs (inclusive).
    pub from_us: Option<i64>,
    /// Latest capture time, unix µs (inclusive).
    pub to_us: Option<i64>,
    /// At most this many items (default 1000, at most 10000).
    pub limit: Option<u32>,
    /// Only track updates with a larger `seq` (paging: pass the last page's `next_after_seq`).
    pub after_seq: Option<u64>,
}

impl RangeQuery {
    pub fn range(&self) -> Result<TimeRange, ApiError> {
        if let (Some(from), Some(to)) = (self.from_us, self.to_us)
            && from > to
        {
            return Err(ApiError::BadRequest(format!(
                "from_us ({from}) is after to_us ({to})"
            )));
        }
        Ok(TimeRange {
            from_us: self.from_us,
            to_us: self.to_us,
        })
    }

    /// `after_seq`, refused (400) beyond what the fleet log can index (`i64::MAX`).
    pub fn after_seq(&self) -> Result<Option<u64>, ApiError> {
        match self.after_seq {
            Some(seq) if i64::try_from(seq).is_err() => Err(ApiError::BadRequest(format!(
                "after_seq must be within 0..={}, not {seq}",
                i64::MAX
            ))),
            seq => Ok(seq),
        }
    }

    pub fn limit(&self) -> Result<u32, ApiError> {
        checked_limit(self.limit)
    }
}

/// A robot's live state. `status` and `tracks` are the wire messages
/// (docs/protocol.md) as last received, `null` before the first.
#[derive(Debug, Serialize, ToSchema)]
pub struct RobotView {
    pub robot_id: String,
    /// Its liveliness token is present.
    pub online: bool,
    pub first_seen_at_us: i64,
    pub last_seen_at_us: i64,
    /// The current online period, while online.
    pub mission_id: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub status: Option<serde_json::Value>,
    #[schema(value_type = Option<Object>)]
    pub tracks: Option<serde_json::Value>,
    pub frame: Option<FrameView>,
    /// Refused payloads by topic.
    pub malformed: BTreeMap<String, u64>,
}

/// The latest frame's metadata.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct FrameView {
    pub frame_seq: u64,
    pub captured_at_us: i64,
    pub width_px: u32,
    pub height_px: u32,
    pub jpeg_quality: u8,
}

impl RobotView {
    pub fn from_snapshot(snapshot: &RobotSnapshot) -> RobotView {
        RobotView {
            robot_id: snapshot.robot_id.to_string(),
            online: snapshot.online,
            first_seen_at_us: snapshot.first_seen_at_us,
            last_seen_at_us: snapshot.last_seen_at_us,
            mission_id: snapshot.mission_id.clone(),
            status: snapshot
                .status
                .as_ref()
                .and_then(|s| serde_json::to_value(&**s).ok()),
            tracks: snapshot
                .tracks
                .as_ref()
                .and_then(|t| serde_json::to_value(&**t).ok()),
            frame: snapshot.frame.as_ref().map(|meta| FrameView {
                frame_seq: meta.frame_seq,
                captured_at_us: meta.captured_at_us,
                width_px: meta.image.width_px,
                height_px: meta.image.height_px,
                jpeg_quality: meta.jpeg_quality,
            }),
            malformed: snapshot.malformed.clone(),
        }
    }
}

/// Every robot seen live by this shore or recorded in the fleet log.
pub async fn all_robots(state: &AppState) -> Result<Vec<RobotView>, ApiError> {
    let mut views: BTreeMap<String, RobotView> = state
        .fleet
        .snapshots()
        .iter()
        .map(|snapshot| {
            (
                snapshot.robot_id.to_string(),
                RobotView::from_snapshot(snapshot),
            )
        })
        .collect();
    for row in state.store.robots().await? {
        views
            .entry(row.robot_id.clone())
            .or_insert_with(|| RobotView {
                robot_id: row.robot_id,
                online: false,
                first_seen_at_us: row.first_seen_at_us,
                last_seen_at_us: row.last_seen_at_us,
                mission_id: None,
                status: None,
                tracks: None,
                frame: None,
                malformed: BTreeMap::new(),
            });
    }
    Ok(views.into_values().collect())
}

/// Every robot: live ones and those only in the fleet log (offline).
#[utoipa::path(get, path = "/api/v1/robots", tag = "robots",
    responses((status = 200, body = [RobotView]), (status = 401, body = ErrorBody)), security(("bearer" = []), ("cookie" = [])))]
pub async fn list_robots(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
) -> Result<axum::Json<Vec<RobotView>>, ApiError> {
    Ok(axum::Json(all_robots(&state).await?))
}

/// One robot.
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}", tag = "robots", params(("robot_id" = String, Path)),
    responses((status = 200, body = RobotView), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn get_robot(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath(robot_id): ApiPath<String>,
) -> Result<axum::Json<RobotView>, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    all_robots(&state)
        .await?
        .into_iter()
        .find(|view| view.robot_id == robot_id.as_str())
        .map(axum::Json)
        .ok_or_else(|| ApiError::NotFound(format!("robot {robot_id} is not known")))
}

#[derive(Debug, Serialize, ToSchema)]
pub struct MissionView {
    pub mission_id: String,
    pub robot_id: String,
    pub started_at_us: i64,
    /// `null` while it lasts.
    pub ended_at_us: Option<i64>,
}

/// A robot's newest missions (online periods), oldest first.
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/missions", tag = "robots", params(("robot_id" = String, Path), LimitQuery),
    responses((status = 200, body = [MissionView]), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn missions(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath(robot_id): ApiPath<String>,
    ApiQuery(query): ApiQuery<LimitQuery>,
) -> Result<axum::Json<Vec<MissionView>>, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let limit = checked_limit(query.limit)?;
    let missions = state.store.missions(&robot_id, limit).await?;
    Ok(axum::Json(
        missions
            .into_iter()
            .map(|m| MissionView {
                mission_id: m.mission_id,
                robot_id: m.robot_id,
                started_at_us: m.started_at_us,
                ended_at_us: m.ended_at_us,
            })
            .collect(),
    ))
}

/// A page of track history.
#[derive(Debug, Serialize, ToSchema)]
pub struct TrackPage {
    pub robot_id: String,
    /// `TrackUpdate` wire messages (docs/protocol.md), by `seq`.
    #[schema(value_type = Vec<Object>)]
    pub updates: Vec<TrackUpdate>,
    /// Pass as `after_seq` for the next page; `null` when this page is the last.
    pub next_after_seq: Option<u64>,
}

/// Track history of a robot by capture time, paged by `seq`.
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/tracks", tag = "robots", params(("robot_id" = String, Path), RangeQuery),
    responses((status = 200, body = TrackPage), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn tracks(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath(robot_id): ApiPath<String>,
    ApiQuery(query): ApiQuery<RangeQuery>,
) -> Result<axum::Json<TrackPage>, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let limit = query.limit()?;
    let page = state
        .store
        .track_page(
            &robot_id,
            query.range()?,
            query.after_seq()?,
            limit,
            PAGE_BYTES,
        )
        .await?;
    let next_after_seq = if page.more {
        page.rows.last().map(|row| row.seq)
    } else {
        None
    };
    let updates = page.rows.into_iter().map(|row| row.update).collect();
    Ok(axum::Json(TrackPage {
        robot_id: robot_id.to_string(),
        updates,
        next_after_seq,
    }))
}

/// Export formats.
#[derive(Debug, Clone, Copy, Deserialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    /// One line per track per update (an update without tracks is one line with empty track columns).
    Csv,
    /// One `TrackUpdate` wire message per line.
    Jsonl,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ExportQuery {
    /// `csv` or `jsonl`.
    #[param(inline)]
    pub format: ExportFormat,
    pub from_us: Option<i64>,
    pub to_us: Option<i64>,
}

/// The CSV header of an export.
pub const CSV_HEADER: &str = "robot_id,seq,frame_seq,captured_at_us,locked_track_id,track_id,class,confidence,state,\
x_norm,y_norm,width_norm,height_norm,x_px,y_px,width_px,height_px,velocity_x_px_s,velocity_y_px_s\n";

/// Export a time range of track history as CSV or JSON Lines (streamed).
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/tracks/export", tag = "robots", params(("robot_id" = String, Path), ExportQuery),
    responses((status = 200, description = "text/csv or application/x-ndjson", content_type = "text/csv"),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn export_tracks(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath(robot_id): ApiPath<String>,
    ApiQuery(query): ApiQuery<ExportQuery>,
) -> Result<Response, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let range = RangeQuery {
        from_us: query.from_us,
        to_us: query.to_us,
        limit: None,
        after_seq: None,
    }
    .range()?;
    let format = query.format;
    let store = state.store.clone();
    let header_chunk = (format == ExportFormat::Csv)
        .then(|| Ok::<_, std::io::Error>(Bytes::from_static(CSV_HEADER.as_bytes())));
    let pages = futures_util::stream::unfold(
        Some((store, None)),
        move |cursor: Option<(Store, Option<u64>)>| {
            let robot_id = robot_id.clone();
            async move {
                let (store, after) = cursor?;
                match store
                    .track_page(&robot_id, range, after, EXPORT_PAGE, PAGE_BYTES)
                    .await
                {
                    Ok(page) if page.rows.is_empty() => None,
                    Ok(TrackRows { rows, more }) => {
                        let last = rows.last().map(|row| row.seq);
                        let mut chunk = String::new();
                        for row in &rows {
                            match format {
                                ExportFormat::Csv => csv_lines(&row.update, &mut chunk),
                                ExportFormat::Jsonl => {
                                    chunk.push_str(&String::from_utf8_lossy(&wire::encode(
                                        &row.update,
                                    )));
                                    chunk.push('\n');
                                }
                            }
                        }
                        let next = if more { Some((store, last)) } else { None };
                        Some((Ok(Bytes::from(chunk)), next))
                    }
                    Err(error) => Some((Err(std::io::Error::other(error.to_string())), None)),
                }
            }
        },
    );
    let body = Body::from_stream(futures_util::stream::iter(header_chunk).chain(pages));
    let (content_type, extension) = match format {
        ExportFormat::Csv => ("text/csv; charset=utf-8", "csv"),
        ExportFormat::Jsonl => ("application/x-ndjson", "jsonl"),
    };
    let disposition = format!("attachment; filename=\"tracks.{extension}\"");
    let mut response = body.into_response();
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    if let Ok(value) = HeaderValue::from_str(&disposition) {
        response
            .headers_mut()
            .insert(header::CONTENT_DISPOSITION, value);
    }
    Ok(response)
}

/// Appends the CSV lines of one update to `out`.
pub fn csv_lines(update: &TrackUpdate, out: &mut String) {
    use std::fmt::Write;
    let locked = update
        .locked_track_id
        .map(|id| id.to_string())
        .unwrap_or_default();
    let prefix = format!(
        "{},{},{},{},{}",
        update.robot_id, update.seq, update.frame_seq, update.captured_at_us, locked
    );
    if update.tracks.is_empty() {
        let _ = writeln!(out, "{prefix},,,,,,,,,,,,,,");
        return;
    }
    for track in &update.tracks {
        let state = serde_json::to_value(track.state)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_default();
        let (n, p) = (&track.bbox_norm, &track.bbox_in_image);
        let _ = writeln!(
            out,
            "{prefix},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            track.track_id,
            csv_field(&track.class),
            track.confidence,
            state,
            n.x,
            n.y,
            n.width,
            n.height,
            p.x,
            p.y,
            p.width,
            p.height,
            track.velocity.x_px_s,
            track.velocity.y_px_s
        );
    }
}

/// One CSV cell. A cell a spreadsheet would run as a formula (it starts with `=`,
/// `+`, `-`, `@`, a tab or a carriage return) gets a leading `'`, as OWASP's CSV
/// injection advice says, so a class name like `=HYPERLINK(...)` stays text.
pub fn csv_field(value: &str) -> String {
    let value = if value.starts_with(['=', '+', '-', '@', '\t', '\r']) {
        format!("'{value}")
    } else {
        value.to_owned()
    };
    if value.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", value.replace('"', "\"\""))
    } else {
        value
    }
}

fn jpeg_response(jpeg: Bytes, captured_at_us: i64, frame_seq: u64) -> Response {
    let mut response = jpeg.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg"));
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    if let Ok(value) = HeaderValue::from_str(&captured_at_us.to_string()) {
        headers.insert("x-captured-at-us", value);
    }
    if let Ok(value) = HeaderValue::from_str(&frame_seq.to_string()) {
        headers.insert("x-frame-seq", value);
    }
    response
}

/// The robot's latest frame as `image/jpeg` (headers `x-captured-at-us`, `x-frame-seq`).
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/frame", tag = "robots", params(("robot_id" = String, Path)),
    responses((status = 200, description = "the JPEG", content_type = "image/jpeg"), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn latest_frame(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath(robot_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let frame = state
        .fleet
        .latest_frame(&robot_id)
        .ok_or_else(|| ApiError::NotFound(format!("no frame from robot {robot_id} yet")))?;
    Ok(jpeg_response(
        frame.jpeg.clone(),
        frame.meta.captured_at_us,
        frame.meta.frame_seq,
    ))
}

/// The MJPEG boundary.
pub const MJPEG_BOUNDARY: &str = "seatrackframe";

/// The robot's frames as an MJPEG stream (`multipart/x-mixed-replace`), latest-only:
/// a slow viewer skips frames, it never queues them. While the robot sends none,
/// the latest is sent again every `ServeLimits::stream_idle_repeat` (10 s), so the
/// write timeout finds a viewer that has gone; before the robot's first frame, an
/// empty line of the multipart preamble is, for the same reason. The stream is a live
/// connection of its session, as a websocket is: logout or a password reset ends
/// it.
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/mjpeg", tag = "live", params(("robot_id" = String, Path)),
    responses((status = 200, description = "multipart/x-mixed-replace stream of JPEGs", content_type = "multipart/x-mixed-replace"),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn mjpeg(
    State(state): State<AppState>,
    AuthUser(user): AuthUser,
    headers: axum::http::HeaderMap,
    ApiPath(robot_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let mut watch = state
        .fleet
        .watch_frame(&robot_id)
        .ok_or_else(|| ApiError::NotFound(format!("robot {robot_id} is not known")))?;
    watch.mark_changed();
    let live = super::auth::live_connection(&state, &user, &headers).await?;
    let closed = live.closed.clone();
    let repeat_every = state.options.limits.stream_idle_repeat;
    let parts = futures_util::stream::unfold(
        (watch, live, false),
        move |(mut watch, live, mut sent_a_frame)| async move {
        loop {
            let (frame, idle) = match tokio::time::timeout(repeat_every, watch.changed()).await {
                Ok(changed) => {
                    changed.ok()?;
                    (watch.borrow_and_update().clone(), false)
                }
                // Idle: the latest frame again, so that a client which has gone
                // is found by the write timeout (`http::STREAM_IDLE_REPEAT`).
                Err(_) => (watch.borrow().clone(), true),
            };
            if frame.is_none() && idle && !sent_a_frame {
                // No frame from the robot yet: an empty line of the multipart
                // preamble (which readers ignore), for the same reason.
                return Some((
                    Ok(Bytes::from_static(b"\r\n")),
                    (watch, live, sent_a_frame),
                ));
            }
            if let Some(frame) = frame {
                sent_a_frame = true;
                let mut part = format!(
                    "--{MJPEG_BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nX-Captured-At-Us: {}\r\n\r\n",
                    frame.jpeg.len(),
                    frame.meta.captured_at_us
                )
                .into_bytes();
                part.extend_from_slice(&frame.jpeg);
                part.extend_from_slice(b"\r\n");
                return Some((
                    Ok::<_, Infallible>(Bytes::from(part)),
                    (watch, live, sent_a_frame),
                ));
            }
        }
    })
    .take_until(async move { closed.cancelled_owned().await });
    let mut response = Body::from_stream(parts).into_response();
    let content_type = format!("multipart/x-mixed-replace; boundary={MJPEG_BOUNDARY}");
    if let Ok(value) = HeaderValue::from_str(&content_type) {
        response.headers_mut().insert(header::CONTENT_TYPE, value);
    }
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    Ok(response)
}

#[derive(Debug, Serialize, ToSchema)]
pub struct RecordedFrameView {
    pub robot_id: String,
    pub captured_at_us: i64,
    pub frame_seq: i64,
    pub size_bytes: i64,
    /// Where to fetch the JPEG.
    pub url: String,
}

/// Recorded frames of a robot in a time range (when recording is on).
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/frames", tag = "robots", params(("robot_id" = String, Path), RangeQuery),
    responses((status = 200, body = [RecordedFrameView]), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn recorded_frames(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath(robot_id): ApiPath<String>,
    ApiQuery(query): ApiQuery<RangeQuery>,
) -> Result<axum::Json<Vec<RecordedFrameView>>, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let frames = state
        .store
        .frames(&robot_id, query.range()?, query.limit()?)
        .await?;
    Ok(axum::Json(
        frames
            .into_iter()
            .map(|f| RecordedFrameView {
                url: format!("/api/v1/robots/{}/frames/{}", f.robot_id, f.captured_at_us),
                robot_id: f.robot_id,
                captured_at_us: f.captured_at_us,
                frame_seq: f.frame_seq,
                size_bytes: f.size_bytes,
            })
            .collect(),
    ))
}

/// One recorded frame as `image/jpeg`.
#[utoipa::path(get, path = "/api/v1/robots/{robot_id}/frames/{captured_at_us}", tag = "robots",
    params(("robot_id" = String, Path), ("captured_at_us" = i64, Path)),
    responses((status = 200, description = "the JPEG", content_type = "image/jpeg"), (status = 400, body = ErrorBody),
        (status = 401, body = ErrorBody), (status = 404, body = ErrorBody)),
    security(("bearer" = []), ("cookie" = [])))]
pub async fn recorded_frame(
    State(state): State<AppState>,
    AuthUser(_user): AuthUser,
    ApiPath((robot_id, captured_at_us)): ApiPath<(String, i64)>,
) -> Result<Response, ApiError> {
    let robot_id = parse_robot_id(&robot_id)?;
    let range = TimeRange {
        from_us: Some(captured_at_us),
        to_us: Some(captured_at_us),
    };
    let frame = state
        .store
        .frames(&robot_id, range, 1)
        .await?
        .into_iter()
        .next()
        .ok_or_else(|| {
            ApiError::NotFound(format!(
                "no recorded frame of {robot_id} at {captured_at_us}"
            ))
        })?;
    let path = state.frames_dir.join(&frame.path);
    let jpeg = tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::NotFound(format!("recorded frame file is gone ({e})")))?;
    Ok(jpeg_response(
        Bytes::from(jpeg),
        frame.captured_at_us,
        u64::try_from(frame.frame_seq).unwrap_or(0),
    ))
}
