-- Agents side by side per run and setting: goal rate, crash rate, mean return, mean steps to
-- goal (the evaluation episodes; two runs' rows are never pooled).
SELECT run_id, setting, agent, count(*) AS n,
       avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate,
       avg(CASE WHEN outcome = 'crash' THEN 1.0 ELSE 0.0 END) AS crash_rate,
       avg(CASE WHEN outcome = 'timeout' THEN 1.0 ELSE 0.0 END) AS timeout_rate,
       avg(discounted_return) AS mean_return,
       avg(steps) FILTER (outcome = 'goal') AS mean_steps_to_goal
FROM episodes
WHERE phase = 'eval'
GROUP BY run_id, setting, agent
ORDER BY run_id, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting, goal_rate DESC, agent;
