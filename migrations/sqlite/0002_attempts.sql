-- River-style attempts: each job has its own cap, and keeps the error of every failed
-- attempt as a JSON array of {"attempt", "at" (unix ms), "worker", "error"}.
ALTER TABLE jobs ADD COLUMN max_attempts INTEGER NOT NULL DEFAULT 3;
ALTER TABLE jobs ADD COLUMN errors TEXT NOT NULL DEFAULT '[]';
