-- Agents side by side per setting: goal rate, crash rate, mean return, mean steps to goal.
SELECT setting, agent, count(*) AS n,
       round(avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END), 4) AS goal_rate,
       round(avg(CASE WHEN outcome = 'crash' THEN 1.0 ELSE 0.0 END), 4) AS crash_rate,
       round(avg(CASE WHEN outcome = 'timeout' THEN 1.0 ELSE 0.0 END), 4) AS timeout_rate,
       round(avg(discounted_return), 4) AS mean_return,
       round(avg(steps) FILTER (outcome = 'goal'), 2) AS mean_steps_to_goal
FROM episodes
WHERE phase = 'eval'
GROUP BY ALL
ORDER BY setting, goal_rate DESC, agent;
