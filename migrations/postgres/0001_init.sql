-- Jobs, their results and the profile databases, on PostgreSQL. The same columns and
-- meanings as migrations/sqlite/ (0001-0003); times are unix milliseconds (BIGINT), so both
-- backends share their SQL.
CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    kind             TEXT NOT NULL DEFAULT 'simulation' CHECK (kind IN ('simulation', 'database')),
    name             TEXT NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    priority         BIGINT NOT NULL DEFAULT 0,
    -- The normalized spec (defaults filled in) and its SHA-256 (a database job: its key).
    spec             TEXT NOT NULL,
    spec_hash        TEXT NOT NULL,
    idempotency_key  TEXT UNIQUE,
    ground_friction  TEXT NOT NULL,
    inner_friction   TEXT NOT NULL,
    created_at       BIGINT NOT NULL,
    started_at       BIGINT,
    finished_at      BIGINT,
    -- The lease: who runs the job and until when; every update by a worker is fenced by it.
    worker           TEXT,
    lease_owner      TEXT,
    lease_expires_at BIGINT,
    attempts         BIGINT NOT NULL DEFAULT 0,
    max_attempts     BIGINT NOT NULL DEFAULT 3,
    -- Earliest time a retried job may be claimed again (capped backoff).
    not_before       BIGINT NOT NULL DEFAULT 0,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    error            TEXT,
    -- Errors of the failed attempts: a JSON array of {"attempt", "at", "worker", "error"}.
    errors           TEXT NOT NULL DEFAULT '[]',
    -- The result's summary (JSON) of a succeeded job, for listings.
    summary          TEXT
);

CREATE INDEX jobs_claim ON jobs (state, priority DESC, created_at);
CREATE INDEX jobs_spec_hash ON jobs (spec_hash);
CREATE INDEX jobs_lease ON jobs (state, lease_expires_at);

CREATE TABLE results (
    job_id         TEXT PRIMARY KEY REFERENCES jobs (id),
    result         TEXT NOT NULL,
    series_columns TEXT NOT NULL,
    series_len     BIGINT NOT NULL,
    series         BYTEA NOT NULL
);

CREATE TABLE databases (
    key        TEXT PRIMARY KEY,
    spec       TEXT NOT NULL,
    body       TEXT NOT NULL,
    source     TEXT NOT NULL,
    rows       BIGINT NOT NULL,
    created_at BIGINT NOT NULL
);
