-- racelog's own: two agents of one evaluation run paired episode by episode (the same
-- initial state and noise: common random numbers), per setting. Variables racelog_a and
-- racelog_b name the agents.
SELECT a.setting,
       count(*) AS n,
       count(*) FILTER (WHERE a.outcome = 'goal' AND b.outcome <> 'goal') AS only_a,
       count(*) FILTER (WHERE a.outcome <> 'goal' AND b.outcome = 'goal') AS only_b,
       count(*) FILTER (WHERE a.outcome = 'goal' AND b.outcome = 'goal') AS both_goal,
       avg(CASE WHEN a.outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate_a,
       avg(CASE WHEN b.outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate_b
FROM episodes a
JOIN episodes b USING (run_id, phase, setting, episode)
WHERE a.phase = 'eval'
  AND a.agent = getvariable('racelog_a')
  AND b.agent = getvariable('racelog_b')
GROUP BY a.setting
ORDER BY a.setting;
