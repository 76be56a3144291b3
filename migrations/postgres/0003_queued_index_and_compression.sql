-- The claim reads the best queued job: a partial index over queued jobs only, in claim order
-- (id breaks ties, so no sort is needed), stays small however many jobs have finished, and
-- also answers the queue limit's count of queued jobs.
CREATE INDEX jobs_queued ON jobs (priority DESC, created_at, id) WHERE state = 'queued';

-- TOAST compression: pglz was the largest single cost of a tiny job on PostgreSQL (14 % of
-- all CPU in a profile of 3000 jobs). The series (binary doubles) hardly compresses: stored
-- out of line uncompressed. The JSON texts compress well: with lz4 where the server has it
-- (10x faster than pglz), else left as they are.
ALTER TABLE results ALTER COLUMN series SET STORAGE EXTERNAL;
DO $$
BEGIN
    ALTER TABLE results ALTER COLUMN document SET COMPRESSION lz4;
    ALTER TABLE jobs ALTER COLUMN spec SET COMPRESSION lz4;
    ALTER TABLE databases ALTER COLUMN body SET COMPRESSION lz4;
EXCEPTION WHEN feature_not_supported THEN
    RAISE NOTICE 'no lz4 in this PostgreSQL build: keeping pglz';
END
$$;
