-- Jobs, their results and the profile databases. Times are unix milliseconds.
CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    name             TEXT NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    priority         INTEGER NOT NULL DEFAULT 0,
    -- The normalized spec (defaults filled in) and its SHA-256.
    spec             TEXT NOT NULL,
    spec_hash        TEXT NOT NULL,
    idempotency_key  TEXT UNIQUE,
    ground_friction  TEXT NOT NULL,
    inner_friction   TEXT NOT NULL,
    created_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    -- The lease: who runs the job and until when; every update by a worker is fenced by it.
    worker           TEXT,
    lease_owner      TEXT,
    lease_expires_at INTEGER,
    attempts         INTEGER NOT NULL DEFAULT 0,
    -- Earliest time a retried job may be claimed again (capped backoff).
    not_before       INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error            TEXT,
    -- The result's summary (JSON) of a succeeded job, for listings.
    summary          TEXT
);

CREATE INDEX jobs_claim ON jobs (state, priority DESC, created_at);
CREATE INDEX jobs_spec_hash ON jobs (spec_hash);
CREATE INDEX jobs_lease ON jobs (state, lease_expires_at);

-- One row per succeeded job. The series are stored compactly as little-endian f64 columns
-- (series_columns names them, in order); the rest of the result is JSON.
CREATE TABLE results (
    job_id         TEXT PRIMARY KEY REFERENCES jobs (id),
    result         TEXT NOT NULL,
    series_columns TEXT NOT NULL,
    series_len     INTEGER NOT NULL,
    series         BLOB NOT NULL
);

-- Profile databases keyed by the hash of what determines their rows.
CREATE TABLE databases (
    key        TEXT PRIMARY KEY,
    spec       TEXT NOT NULL,
    body       TEXT NOT NULL,
    source     TEXT NOT NULL,
    rows       INTEGER NOT NULL,
    created_at INTEGER NOT NULL
);
