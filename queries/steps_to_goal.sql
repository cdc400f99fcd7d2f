-- Mean number of steps of the episodes that reached the goal.
SELECT run_id, phase, agent, setting, count(*) AS n_goal,
       avg(steps) AS mean_steps, min(steps) AS min_steps, max(steps) AS max_steps
FROM episodes
WHERE outcome = 'goal'
GROUP BY ALL
ORDER BY run_id, phase, agent, setting;
