-- no-transaction
-- The series blob becomes the last column of a result row. SQLite keeps a row's columns in
-- order and a value larger than a page in a chain of overflow pages, so reading a column
-- stored after the series (`document` and `series_apart`, added by 0004 and 0007) walked
-- every page of the series first: a plot window or a page of an 80 MB result touched 80 MB.
-- The table is rebuilt the way SQLite documents (as in 0006): foreign keys off, a new table,
-- the rows copied, the old one dropped, the new one renamed, all in one
-- transaction; run again after a crash before sqlx recorded it, it rebuilds once more and
-- changes nothing. It copies every result once: the file needs that much free space for it.
PRAGMA foreign_keys = OFF;
BEGIN IMMEDIATE;
DROP TABLE IF EXISTS results_new;
CREATE TABLE results_new (
    job_id         TEXT PRIMARY KEY REFERENCES jobs (id),
    result         TEXT NOT NULL,
    document       BLOB,
    series_apart   INTEGER NOT NULL DEFAULT 0,
    series_columns TEXT NOT NULL,
    series_len     INTEGER NOT NULL,
    series         BLOB NOT NULL
);
INSERT INTO results_new (job_id, result, document, series_apart, series_columns, series_len, series)
    SELECT job_id, result, document, series_apart, series_columns, series_len, series FROM results;
DROP TABLE results;
ALTER TABLE results_new RENAME TO results;
COMMIT;
PRAGMA foreign_keys = ON;
