-- A simulation's result is stored apart (server/src/document.rs): `document` holds its
-- records (the result without its series), the series are kept once, as the columns, and a
-- fetch splices the served document from the two. Rows written before hold the whole
-- document (series_apart = 0), and are served as they are.
ALTER TABLE results ADD COLUMN series_apart INTEGER NOT NULL DEFAULT 0;
