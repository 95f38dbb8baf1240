//! seatrack on shore: fleet ingest, fleet state, the fleet log and the REST + websocket API (landing issue by issue).
