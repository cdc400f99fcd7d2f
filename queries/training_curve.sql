-- Mean return over the last 100 training episodes, by episode (episodes from exploring
-- starts, recorded under their RS setting, form their own curve).
SELECT run_id, agent, setting, episode,
       avg(total_reward) OVER w AS mean_reward_100,
       avg(discounted_return) OVER w AS mean_return_100,
       avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) OVER w AS goal_rate_100
FROM episodes
WHERE phase = 'train'
WINDOW w AS (PARTITION BY run_id, agent, setting ORDER BY episode ROWS BETWEEN 99 PRECEDING AND CURRENT ROW)
ORDER BY run_id, agent, episode;
