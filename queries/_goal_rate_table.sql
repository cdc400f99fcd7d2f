-- racelog's own: goal rate per agent (rows) and setting (columns) of the evaluation runs in
-- view, as `racelog study` prints it at the end.
PIVOT (
    SELECT agent, setting, avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal
    FROM episodes WHERE phase = 'eval' GROUP BY ALL
) ON setting USING first(goal) ORDER BY agent;
