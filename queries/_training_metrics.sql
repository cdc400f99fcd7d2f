-- racelog's own: every training metric of the runs in view, as `racelog replay --training`
-- draws them, plus each DQN run's goal rate over its last 100 training episodes
-- (goal_rate_100, at the episode count).
SELECT run_id, agent, metric, index, value FROM metrics
UNION ALL
SELECT run_id, agent, 'goal_rate_100' AS metric, n AS index, rate AS value
FROM (
    SELECT run_id, agent, episode + 1 AS n,
           avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) OVER (
               PARTITION BY run_id, agent ORDER BY episode ROWS BETWEEN 99 PRECEDING AND CURRENT ROW
           ) AS rate
    FROM episodes WHERE phase = 'train'
)
ORDER BY run_id, agent, metric, index;
