-- seatrack fleet log, schema 1. One file for SQLite and PostgreSQL: only types and
-- syntax both accept (TEXT, BIGINT, DOUBLE PRECISION; natural or UUID text keys, no
-- autoincrement; ON CONFLICT upserts), so the two backends cannot drift.
-- Times are unix microseconds (BIGINT), booleans are not used.

CREATE TABLE robots (
    robot_id TEXT PRIMARY KEY,
    first_seen_at_us BIGINT NOT NULL,
    last_seen_at_us BIGINT NOT NULL,
    -- Journal sequence number from which the next backfill starts: every entry below
    -- it has been read from the edge journal (and deduplicated into this log).
    journal_cursor BIGINT NOT NULL DEFAULT 0
);

-- A robot's online period, from its liveliness token appearing to it going away.
CREATE TABLE missions (
    mission_id TEXT PRIMARY KEY,
    robot_id TEXT NOT NULL REFERENCES robots (robot_id),
    started_at_us BIGINT NOT NULL,
    ended_at_us BIGINT
);
CREATE INDEX missions_by_robot ON missions (robot_id, started_at_us);

-- One row per TrackUpdate. (robot_id, seq) is unique: live ingest and backfill both
-- insert with ON CONFLICT DO NOTHING, so every journal entry lands exactly once.
CREATE TABLE tracks (
    robot_id TEXT NOT NULL,
    seq BIGINT NOT NULL,
    frame_seq BIGINT NOT NULL,
    captured_at_us BIGINT NOT NULL,
    received_at_us BIGINT NOT NULL,
    locked_track_id BIGINT,
    track_count BIGINT NOT NULL,
    -- 'live' (from the tracks subscription) or 'backfill' (from the edge journal).
    source TEXT NOT NULL,
    -- The TrackUpdate as its wire JSON (docs/protocol.md).
    body TEXT NOT NULL,
    PRIMARY KEY (robot_id, seq)
);
CREATE INDEX tracks_by_time ON tracks (robot_id, captured_at_us);

-- Recorded JPEG frames (optional, capped); the files live under <data-dir>/frames.
CREATE TABLE frames (
    robot_id TEXT NOT NULL,
    captured_at_us BIGINT NOT NULL,
    frame_seq BIGINT NOT NULL,
    path TEXT NOT NULL,
    size_bytes BIGINT NOT NULL,
    PRIMARY KEY (robot_id, captured_at_us, frame_seq)
);

-- The audit log: every command an operator sent, who, when, what and the ack.
CREATE TABLE commands (
    command_id TEXT PRIMARY KEY,
    robot_id TEXT NOT NULL,
    issued_by TEXT NOT NULL,
    issued_at_us BIGINT NOT NULL,
    action_type TEXT NOT NULL,
    -- The CommandAction as its wire JSON.
    action TEXT NOT NULL,
    -- 'pending', 'accepted', 'rejected' or 'timeout'.
    outcome TEXT NOT NULL,
    reason TEXT,
    detail TEXT,
    acked_at_us BIGINT,
    ack_seq BIGINT
);
CREATE INDEX commands_by_time ON commands (issued_at_us);

CREATE TABLE events (
    event_id TEXT PRIMARY KEY,
    robot_id TEXT,
    at_us BIGINT NOT NULL,
    kind TEXT NOT NULL,
    detail TEXT NOT NULL
);
CREATE INDEX events_by_time ON events (at_us);

CREATE TABLE users (
    username TEXT PRIMARY KEY,
    -- 'viewer', 'operator' or 'admin'.
    role TEXT NOT NULL,
    -- argon2id PHC string.
    password_hash TEXT NOT NULL,
    created_at_us BIGINT NOT NULL
);

CREATE TABLE sessions (
    -- SHA-256 of the bearer token, hex: a leaked database does not leak sessions.
    token_hash TEXT PRIMARY KEY,
    username TEXT NOT NULL REFERENCES users (username) ON DELETE CASCADE,
    created_at_us BIGINT NOT NULL,
    expires_at_us BIGINT NOT NULL
);
