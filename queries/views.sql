-- racelog views over a recordings root. Relative paths resolve against the
-- current directory (or DuckDB's file_search_path): run from inside the root,
--   cd recordings && duckdb -c ".read ../queries/views.sql" -c ".read ../queries/success_rate.sql"
-- `racelog query` sets file_search_path to --root and racelog_runs to the --run ids.
SET VARIABLE racelog_runs = coalesce(getvariable('racelog_runs'), ['*']);

-- smc (racelog eval --precision) is in every runs view, NULL where a run has none
CREATE OR REPLACE VIEW runs AS
SELECT * FROM read_json(
    list_transform(getvariable('racelog_runs'), lambda r: r || '/run.json'),
    union_by_name = true, format = 'auto')
UNION ALL BY NAME SELECT NULL::STRUCT(precision DOUBLE, confidence DOUBLE, bound VARCHAR,
    episodes BIGINT, per_cell BOOLEAN) AS smc WHERE false;

CREATE OR REPLACE VIEW episodes AS
SELECT * FROM read_parquet(
    list_transform(getvariable('racelog_runs'), lambda r: r || '/episodes/*.parquet'),
    union_by_name = true);

CREATE OR REPLACE VIEW steps AS
SELECT * FROM read_parquet(
    list_transform(getvariable('racelog_runs'), lambda r: r || '/steps/*.parquet'),
    union_by_name = true);

CREATE OR REPLACE VIEW metrics AS
SELECT * FROM read_parquet(
    list_transform(getvariable('racelog_runs'), lambda r: r || '/metrics/*.parquet'),
    union_by_name = true);

-- Exact figures (racelog eval --exact; runs recorded before the table existed have none:
-- a root holding only such runs has no files here, and this view fails to bind).
CREATE OR REPLACE VIEW exact AS
SELECT * FROM read_parquet(
    list_transform(getvariable('racelog_runs'), lambda r: r || '/exact/*.parquet'),
    union_by_name = true);
