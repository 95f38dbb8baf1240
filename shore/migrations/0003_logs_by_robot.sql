-- The events panel and the command audit log filtered by robot (`?robot_id=`):
-- without these, the time indexes were walked over every row and filtered, and a
-- robot with no rows cost a scan of the whole table whatever the limit.
CREATE INDEX events_by_robot ON events (robot_id, at_us);
CREATE INDEX commands_by_robot ON commands (robot_id, issued_at_us);
