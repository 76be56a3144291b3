-- no-transaction
-- A third kind of work, friction identification (`fit`: spec = a fit spec, result = the
-- estimates and the fitted trajectory). SQLite cannot change a column's CHECK in place, so
-- the jobs table is rebuilt the way SQLite documents (https://sqlite.org/lang_altertable.html,
-- "making other kinds of table schema changes"): foreign keys off (results.job_id refers to
-- jobs), a new table, the rows copied, the old one dropped, the new one renamed, the indexes
-- made again, the references checked, all in one transaction. Run again after a crash before
-- sqlx recorded it, it rebuilds once more and changes nothing.
PRAGMA foreign_keys = OFF;
BEGIN IMMEDIATE;
DROP TABLE IF EXISTS jobs_new;
CREATE TABLE jobs_new (
    id               TEXT PRIMARY KEY,
    name             TEXT NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    priority         INTEGER NOT NULL DEFAULT 0,
    spec             TEXT NOT NULL,
    spec_hash        TEXT NOT NULL,
    idempotency_key  TEXT UNIQUE,
    ground_friction  TEXT NOT NULL,
    inner_friction   TEXT NOT NULL,
    created_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    worker           TEXT,
    lease_owner      TEXT,
    lease_expires_at INTEGER,
    attempts         INTEGER NOT NULL DEFAULT 0,
    not_before       INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error            TEXT,
    summary          TEXT,
    max_attempts     INTEGER NOT NULL DEFAULT 3,
    errors           TEXT NOT NULL DEFAULT '[]',
    kind             TEXT NOT NULL DEFAULT 'simulation' CHECK (kind IN ('simulation', 'database', 'fit'))
);
INSERT INTO jobs_new (id, name, state, priority, spec, spec_hash, idempotency_key, ground_friction,
                      inner_friction, created_at, started_at, finished_at, worker, lease_owner,
                      lease_expires_at, attempts, not_before, cancel_requested, error, summary,
                      max_attempts, errors, kind)
    SELECT id, name, state, priority, spec, spec_hash, idempotency_key, ground_friction,
           inner_friction, created_at, started_at, finished_at, worker, lease_owner,
           lease_expires_at, attempts, not_before, cancel_requested, error, summary,
           max_attempts, errors, kind
    FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_new RENAME TO jobs;
CREATE INDEX jobs_claim ON jobs (state, priority DESC, created_at);
CREATE INDEX jobs_spec_hash ON jobs (spec_hash);
CREATE INDEX jobs_lease ON jobs (state, lease_expires_at);
CREATE INDEX jobs_queued ON jobs (priority DESC, created_at, id) WHERE state = 'queued';
COMMIT;
PRAGMA foreign_keys = ON;
