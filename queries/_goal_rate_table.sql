-- racelog's own: goal rate per agent (rows) and setting (columns, in the paper's order) of
-- the evaluation runs in view, as `racelog study` prints it at the end.
PIVOT (
    SELECT agent, setting, avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal
    FROM episodes WHERE phase = 'eval' GROUP BY ALL
) ON setting IN ('NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N')
USING first(goal) ORDER BY agent;
