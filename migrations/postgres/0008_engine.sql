-- The engine that made a job's outcome and a database's rows (capsubot_sim::ENGINE_REVISION
-- and the release version). Rows stored before these columns were made by revision 1
-- (release 0.1.0): the default. A job's revision is the submitting replica's until the job
-- ends, then the revision of the replica that ran it, which also writes engine_version; the
-- dedupe lookup matches only jobs of the asking replica's revision. Nothing stored is rewritten.
ALTER TABLE jobs ADD COLUMN engine_revision BIGINT NOT NULL DEFAULT 1;
ALTER TABLE jobs ADD COLUMN engine_version TEXT;
ALTER TABLE databases ADD COLUMN engine_revision BIGINT NOT NULL DEFAULT 1;
ALTER TABLE databases ADD COLUMN engine_version TEXT;
