-- One row per sweep and parameter combination: the metric (the `best` agent's goal rate in
-- the sweep's metric setting, named in column metric) over the seeds, its mean and 95%
-- t-interval.
-- `racelog query sweep --sweep ID` sets racelog_sweep; without it every sweep is listed.
WITH trials AS (
    SELECT run_id,
           json_extract_string(to_json(runs), '$.tags.sweep') AS sweep,
           json_extract_string(to_json(runs), '$.tags.params') AS params,
           json_extract_string(to_json(runs), '$.tags.metric') AS metric,
           seed
    FROM runs
), scores AS (
    SELECT t.sweep, t.params, t.metric, t.seed,
           avg(CASE WHEN e.outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate
    FROM episodes e JOIN trials t USING (run_id)
    WHERE t.sweep IS NOT NULL
      AND t.sweep = coalesce(getvariable('racelog_sweep'), t.sweep)
      AND e.phase = 'eval' AND e.agent = e.run_id || ':best' AND e.setting = t.metric
    GROUP BY ALL
), t975 AS (  -- Student's t, 97.5% quantile, by degrees of freedom
    SELECT unnest(range(1, 11)) AS df,
           unnest([12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228]) AS t
)
SELECT s.sweep, s.params, 'goal rate in ' || s.metric AS metric, count(*) AS seeds, avg(goal_rate) AS mean,
       -- a rate: the interval is cut to [0, 1]; over one seed it is undefined (NULL)
       CASE WHEN count(*) > 1 THEN greatest(0.0, avg(goal_rate) - coalesce(t.t, 1.96)
            * stddev_samp(goal_rate) / sqrt(count(*))) END AS lo,
       CASE WHEN count(*) > 1 THEN least(1.0, avg(goal_rate) + coalesce(t.t, 1.96)
            * stddev_samp(goal_rate) / sqrt(count(*))) END AS hi,
       min(goal_rate) AS worst, max(goal_rate) AS best
FROM scores s LEFT JOIN t975 t ON t.df = (SELECT count(*) FROM scores x
                                         WHERE x.sweep = s.sweep AND x.params = s.params) - 1
GROUP BY s.sweep, s.params, s.metric, t.t
ORDER BY s.sweep, mean DESC, s.params;
