-- racelog's own: each candidate's goal rate per setting in a validation run, how a study
-- picks the best candidate per method and setting (the paper's selection).
SELECT agent, setting, avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate
FROM episodes WHERE phase = 'eval' GROUP BY ALL;
