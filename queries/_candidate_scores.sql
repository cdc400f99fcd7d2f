-- racelog's own: each candidate's mean goal rate over the settings of a validation run,
-- how a study picks one agent per method.
SELECT agent, avg(goal_rate) AS mean_goal_rate FROM (
    SELECT agent, setting, avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate
    FROM episodes WHERE phase = 'eval' GROUP BY ALL
) GROUP BY agent;
