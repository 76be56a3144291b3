-- A simulation's result is stored apart (server/src/document.rs): `document` holds its
-- records (the result without its series), the series are kept once, as the columns, and a
-- fetch splices the served document from the two. Rows written before hold the whole
-- document (series_apart = false), and are served as they are. A constant default: no rewrite.
ALTER TABLE results ADD COLUMN series_apart BOOLEAN NOT NULL DEFAULT FALSE;
ALTER TABLE results SET (toast_tuple_target = 8160);
