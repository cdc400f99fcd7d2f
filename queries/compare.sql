-- Agents side by side per run and setting, in 100 columns: goal, crash and timeout rates,
-- mean discounted return, mean steps of the episodes that reach the goal (the evaluation
-- episodes; two runs' rows are never pooled). A run's own agents are named without its
-- run id (`best` for RUN:best).
SELECT run_id, setting,
       CASE WHEN starts_with(agent, run_id || ':') THEN substr(agent, length(run_id) + 2)
            ELSE agent END AS agent,
       count(*) AS n,
       avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal,
       avg(CASE WHEN outcome = 'crash' THEN 1.0 ELSE 0.0 END) AS crash,
       avg(CASE WHEN outcome = 'timeout' THEN 1.0 ELSE 0.0 END) AS timeout,
       avg(discounted_return) AS "return",
       avg(steps) FILTER (outcome = 'goal') AS steps
FROM episodes
WHERE phase = 'eval'
GROUP BY run_id, setting, 3
ORDER BY run_id, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting, goal DESC, agent;
