-- The series columns (binary doubles) were stored out of line uncompressed, since pglz cost
-- more CPU than it saved. lz4 does compress them: a tiny job's 14 880 bytes become 6 189
-- (the document, 26 391 bytes of JSON, was lz4 already: 9 894), so a finished job writes a
-- third less to the WAL and the TOAST table. Only where the server has lz4; else unchanged.
-- Applies to values stored from now on; older rows stay as they are and read the same.
DO $$
BEGIN
    ALTER TABLE results ALTER COLUMN series SET COMPRESSION lz4;
    ALTER TABLE results ALTER COLUMN series SET STORAGE EXTENDED;
EXCEPTION WHEN feature_not_supported THEN
    RAISE NOTICE 'no lz4 in this PostgreSQL build: the series stay uncompressed';
END
$$;
