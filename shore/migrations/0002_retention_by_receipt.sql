-- Retention and the frame recording cap go by the shore's clock, not the robot's:
-- a Raspberry Pi has no real-time clock, and one that boots at sea without time
-- dates its frames in 1970 (purged at once) or, with a bad fix, in the future
-- (never purged, and never the oldest).
CREATE INDEX tracks_by_receipt ON tracks (received_at_us);
-- Frames recorded before this migration: their capture time is the best there is.
ALTER TABLE frames ADD COLUMN received_at_us BIGINT NOT NULL DEFAULT 0;
UPDATE frames SET received_at_us = captured_at_us;
CREATE INDEX frames_by_receipt ON frames (received_at_us);
