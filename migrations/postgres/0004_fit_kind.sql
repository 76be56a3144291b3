-- A third kind of work, friction identification (`fit`: spec = a fit spec, result = the
-- estimates and the fitted trajectory). The CHECK is replaced by a wider one in the
-- migration's transaction; adding it reads every job once to validate it.
ALTER TABLE jobs DROP CONSTRAINT jobs_kind_check,
    ADD CONSTRAINT jobs_kind_check CHECK (kind IN ('simulation', 'database', 'fit'));
