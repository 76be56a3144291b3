-- A result is stored as the JSON document it is served as (served without parsing); the
-- series stays as columns (series_columns/len/series) for CSV and plots. `result` (the
-- result without its series) is kept for rows written before this migration and is empty
-- in newer rows.
ALTER TABLE results ADD COLUMN document BLOB;
