-- Mean number of steps of the episodes that reached the goal.
SELECT run_id, phase, agent, setting, count(*) AS n_goal,
       avg(steps) AS mean_steps, min(steps) AS min_steps, max(steps) AS max_steps
FROM episodes
WHERE outcome = 'goal'
GROUP BY run_id, phase, agent, setting
ORDER BY run_id, phase, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting;  -- the paper's order
