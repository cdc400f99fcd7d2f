-- Mean discounted return (gamma 0.99) and mean total reward over all episodes.
SELECT run_id, phase, agent, setting, count(*) AS n,
       round(avg(discounted_return), 4) AS mean_discounted_return,
       round(stddev_samp(discounted_return) / sqrt(count(*)), 4) AS stderr,
       round(avg(total_reward), 4) AS mean_total_reward
FROM episodes
GROUP BY ALL
ORDER BY run_id, phase, agent, setting;
