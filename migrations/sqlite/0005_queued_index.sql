-- The claim reads the best queued job: a partial index over queued jobs only, in claim order
-- (id breaks ties, so no sort is needed), stays small however many jobs have finished, and
-- also answers the queue limit's count of queued jobs.
CREATE INDEX jobs_queued ON jobs (priority DESC, created_at, id) WHERE state = 'queued';
