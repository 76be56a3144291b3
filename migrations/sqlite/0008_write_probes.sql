-- One row per server instance, rewritten by the store's write probe: a write that needs new
-- space (a WAL frame, a page), so that a store refused for want of space (SQLITE_FULL) learns
-- when it can write again without waiting for a client's job to try.
CREATE TABLE write_probes (
    instance TEXT PRIMARY KEY,
    at BIGINT NOT NULL,
    pad BLOB NOT NULL
);
