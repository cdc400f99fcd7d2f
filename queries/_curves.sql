-- racelog's own: the training curves of the runs in view (the rows of the query
-- _training_metrics, which racelog puts in the braces below), each downsampled to at most
-- $points buckets of its index: per bucket the mean index and value and the lowest and
-- highest value (the envelope a plot shades).
WITH m AS (
    SELECT * FROM ({training_metrics}) WHERE isfinite(value)
), span AS (
    SELECT run_id, agent, metric, min(index) AS lo, max(index) AS hi, count(*) AS n
    FROM m GROUP BY ALL
)
SELECT m.run_id, m.agent, m.metric,
       CASE WHEN s.n <= $points THEN m.index
            ELSE floor((m.index - s.lo) * $points / (s.hi - s.lo + 1)) END AS bucket,
       avg(m.index) AS index, avg(m.value) AS value, min(m.value) AS lo, max(m.value) AS hi,
       count(*) AS n
FROM m JOIN span s USING (run_id, agent, metric)
GROUP BY ALL
ORDER BY m.run_id, m.agent, m.metric, bucket;
