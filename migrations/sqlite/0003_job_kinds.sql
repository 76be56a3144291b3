-- Two kinds of work share the queue: simulations (spec = a job spec) and profile-database
-- builds (spec = a database spec, spec_hash = the database key).
ALTER TABLE jobs ADD COLUMN kind TEXT NOT NULL DEFAULT 'simulation' CHECK (kind IN ('simulation', 'database'));
